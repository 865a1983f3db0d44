"""A real S3-compatible HTTP server for tests and benchmarks: moto's server mode on a free
local port, behind a small TCP proxy that counts the object bytes served and can cut a
response mid-stream (a dropped connection).

Clients reach it the way they reach any S3 endpoint: s3fs over HTTP, configured only by the
environment (``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID`` ...) that :meth:`S3Server.env`
returns, so Dask worker processes started afterwards see the same server.
"""

from __future__ import annotations

import logging
import re
import socket
import threading
import urllib.request
from dataclasses import dataclass, field

_REQUEST = re.compile(rb"^(GET|HEAD|PUT|POST|DELETE) (\S+) HTTP/1\.[01]\r\n")
_RANGE = re.compile(rb"\r\nrange: *bytes=(\d+)-", re.I)


@dataclass
class Cut:
    """Cut the response to GETs of keys containing ``key`` (of a range that starts at object
    byte ``from_byte`` or later) after ``after`` bytes, ``times`` times (None: every time)."""

    key: str
    after: int
    times: int | None = None
    from_byte: int = 0


@dataclass
class _Stats:
    object_gets: int = 0
    object_bytes: int = 0
    cuts: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


class _Proxy:
    def __init__(self, upstream: tuple[str, int]) -> None:
        self.upstream = upstream
        self.cuts: list[Cut] = []
        self.stats = _Stats()
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self._stop = False
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._stop:
            try:
                client, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(client,), daemon=True).start()

    def _serve(self, client: socket.socket) -> None:
        try:
            server = socket.create_connection(self.upstream)
        except OSError:
            client.close()
            return
        current: dict = {"path": None, "sent": 0, "cut": None}

        def up() -> None:  # client -> server; notes each request line
            try:
                while data := client.recv(1 << 16):
                    m = _REQUEST.match(data)
                    if m:
                        path = m.group(2).decode()
                        is_object = m.group(1) == b"GET" and "?" not in path \
                            and path.strip("/").count("/") >= 1
                        r = _RANGE.search(data)
                        start = int(r.group(1)) if r else 0
                        current.update(path=path if is_object else None, sent=0,
                                       cut=self._cut_for(path, start) if is_object else None)
                        if is_object:
                            with self.stats.lock:
                                self.stats.object_gets += 1
                    server.sendall(data)
            except OSError:
                pass
            finally:
                _close(server)

        threading.Thread(target=up, daemon=True).start()
        try:
            while data := server.recv(1 << 16):
                cut = current["cut"]
                if cut is not None and current["sent"] + len(data) > cut.after:
                    client.sendall(data[:max(0, cut.after - current["sent"])])
                    with self.stats.lock:
                        self.stats.cuts += 1
                    break
                client.sendall(data)
                if current["path"] is not None:
                    current["sent"] += len(data)
                    with self.stats.lock:
                        self.stats.object_bytes += len(data)
        except OSError:
            pass
        finally:
            _close(client)
            _close(server)

    def _cut_for(self, path: str, start: int) -> Cut | None:
        with self.stats.lock:
            for cut in self.cuts:
                if cut.key in path and start >= cut.from_byte and (cut.times is None
                                                                   or cut.times > 0):
                    if cut.times is not None:
                        cut.times -= 1
                    return cut
        return None

    def close(self) -> None:
        self._stop = True
        _close(self.sock)


def _close(s: socket.socket) -> None:
    try:
        s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    s.close()


class S3Server:
    """moto's S3 server (real HTTP) on 127.0.0.1, reached through the counting proxy."""

    def __init__(self) -> None:
        from moto.server import ThreadedMotoServer

        logging.getLogger("werkzeug").setLevel(logging.ERROR)
        self.moto = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
        self.moto.start()
        host, port = self.moto.get_host_and_port()
        self.direct = f"http://{host}:{port}"
        self.proxy = _Proxy((host, port))
        self.endpoint = f"http://127.0.0.1:{self.proxy.port}"

    def env(self) -> dict[str, str]:
        """The environment an S3 client needs (no credentials in any config or manifest)."""
        return {"AWS_ENDPOINT_URL": self.endpoint, "AWS_ACCESS_KEY_ID": "testing",
                "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}

    @property
    def stats(self) -> _Stats:
        return self.proxy.stats

    def reset_stats(self) -> None:
        with self.proxy.stats.lock:
            self.proxy.stats.object_gets = self.proxy.stats.object_bytes = 0
            self.proxy.stats.cuts = 0

    def cut(self, key: str, after: int, times: int | None = None, from_byte: int = 0) -> Cut:
        c = Cut(key, after, times, from_byte)
        self.proxy.cuts.append(c)
        return c

    def clear_cuts(self) -> None:
        self.proxy.cuts.clear()

    def require_auth(self, on: bool) -> None:
        """Make the server check credentials (unknown keys then get 403) or stop checking."""
        req = urllib.request.Request(f"{self.direct}/moto-api/reset-auth",
                                     data=b"0" if on else b"inf", method="POST",
                                     headers={"Content-Type": "text/plain"})
        urllib.request.urlopen(req, timeout=10).read()

    def close(self) -> None:
        self.proxy.close()
        self.moto.stop()
