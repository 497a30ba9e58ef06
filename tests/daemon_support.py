"""A RigService on the virtual rig at 20x, served on a Unix socket in this process: what the
daemon tests share."""
import threading
from contextlib import contextmanager

from rigd.service.daemon import RigService, UnixControlServer
from rigd.service.runner import SimSession
from rigd.sim_command import make_device


@contextmanager
def serving(service, path):
    """`service`'s loop and a Unix-socket server at `path`, while the block runs."""
    server = UnixControlServer(path, service)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    loop = threading.Thread(target=service.run, daemon=True)
    loop.start()
    try:
        yield
    finally:
        service.shutdown()
        loop.join(5)
        server.shutdown()
        server.server_close()


@contextmanager
def served_daemon(tmp_path, settings):
    """(socket path, service, device) while the service's loop and server run."""
    device, _ = make_device(False)
    service = RigService(SimSession(device, speedup=20.0), settings)
    path = tmp_path / "rigd.sock"
    with serving(service, path):
        yield path, service, device
