"""`rigd serve`: the daemon. One control loop at a fixed rate, one job at a time, stop and
e-stop preempting anything, and local control sockets. In three rooms:

  protocol.py   the request schema (pydantic, discriminated on `cmd`), limits, error form
  scheduler.py  RigService: the loop thread and its work items (the dispatch table)
  servers.py    the Unix and TCP listeners (socket placement, token, size limits) and Client

This module keeps the names older code imports.
"""
from rigd.service.protocol import COMMANDS, MAX_LINE, BadRequest, parse  # noqa: F401
from rigd.service.scheduler import RigService, Work  # noqa: F401
from rigd.service.servers import (  # noqa: F401
    Client, SocketSecurityError, TcpControlServer, UnixControlServer, default_socket, prepare_socket_path,
    read_token_file, write_token_file)
