"""The daemon's web page (`rigd serve --web [PORT]`): a page and a small HTTP API beside the
control socket, served from files in this package (no build step, nothing fetched).

  access.py    the token in the URL, then a cookie (as Jupyter does it)
  feed.py      live status snapshots for the page, never waited on by the daemon
  schedules.py the examples, the dry run and the resume point of a schedule the page sends
  history.py   the run folders, their jobs, reports and recordings
  viewer.py    Rerun's web viewer on the daemon's live stream, started when asked for
  server.py    the HTTP server: routes, and every command through the service's handle()
  static/      the page: index.html, app.js, style.css
"""

DEFAULT_PORT = 8787        # `rigd serve --web` without a port (here: the parser imports only this)
