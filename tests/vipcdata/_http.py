"""A real HTTP server on 127.0.0.1 in a thread (Python's http.server) for the remote-read tests.

It serves a folder with ``Range`` support (``bytes=N-``, as the reader asks) and can misbehave per
file, as object stores and proxies do: close the connection or reset it (RST) part way through
the body, answer 503, or ignore ranges. Every request is logged.
"""

from __future__ import annotations

import socket
import struct
import threading
import urllib.parse
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path


@dataclass
class Faults:
    """Misbehaviour for one file; each count is spent one request at a time."""

    drops: int = 0  # responses cut part way through their body
    cut: float = 0.5  # where, as a fraction of the body
    reset: bool = False  # cut with a TCP reset instead of a clean close
    errors: int = 0  # 503 answers before any body


@dataclass
class Request:
    path: str
    range: str | None
    status: int
    sent: int = 0


@dataclass
class ShardServer:
    root: Path
    ranges: bool = True
    faults: dict = field(default_factory=dict)  # file name -> Faults
    log: list = field(default_factory=list)

    def __post_init__(self):
        self._lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def finish(self):
                try:
                    super().finish()
                except (OSError, ValueError):
                    pass  # a connection this handler cut on purpose

            def do_GET(self):
                server._get(self)

        class Server(ThreadingHTTPServer):
            daemon_threads = True

            def handle_error(self, request, client_address):
                pass

        self.httpd = Server(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_port}"
        self._thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()

    def requests(self, suffix: str = ".tar") -> list[Request]:
        with self._lock:
            return [r for r in self.log if r.path.endswith(suffix)]

    def _get(self, h: BaseHTTPRequestHandler) -> None:
        rel = urllib.parse.unquote(urllib.parse.urlparse(h.path).path).lstrip("/")
        path = self.root / rel
        rng = h.headers.get("Range")
        rec = Request("/" + rel, rng, 0)
        with self._lock:
            self.log.append(rec)
            fault = self.faults.get(path.name)
            error = fault is not None and fault.errors > 0
            drop = fault is not None and not error and fault.drops > 0
            if error:
                fault.errors -= 1
            elif drop:
                fault.drops -= 1
        if not path.is_file():
            rec.status = 404
            h.send_error(404)
            return
        if error:
            rec.status = 503
            h.send_error(503)
            return
        data = path.read_bytes()
        start = 0
        if rng and self.ranges and rng.startswith("bytes="):
            start = int(rng[6:].partition("-")[0])
        body = data[start:]
        rec.status = 206 if start else 200
        h.send_response(rec.status)
        h.send_header("Content-Length", str(len(body)))
        if start:
            h.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        h.end_headers()
        if drop:
            stop = int(len(body) * fault.cut)
            rec.sent = stop  # before the client can see the bytes: the log is read after
            h.wfile.write(body[:stop])
            h.wfile.flush()
            if fault.reset:
                h.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER,
                                        struct.pack("ii", 1, 0))
            h.connection.close()
            return
        rec.sent = len(body)
        h.wfile.write(body)
