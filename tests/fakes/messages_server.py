"""A fake Messages API on a real loopback socket: any ``httpx2`` handler (``tests.fakes.messages_api.FakeMessagesAPI``) served
over HTTP, so a whole flow (its worker threads, the SDK it builds from ANTHROPIC_BASE_URL) talks to it exactly as
it would to the API or a gateway. Listens on 127.0.0.1 only."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx2

Handler = Callable[[httpx2.Request], httpx2.Response]


def _http_handler(handler: Handler) -> type[BaseHTTPRequestHandler]:
    class _Adapter(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def _serve(self) -> None:
            length = int(self.headers.get("content-length") or 0)
            body = self.rfile.read(length) if length else b""
            request = httpx2.Request(self.command, f"http://{self.headers.get('host', 'localhost')}{self.path}",
                                     headers=list(self.headers.items()), content=body)
            response = handler(request)
            data = response.read()
            self.send_response(response.status_code)
            skip = {"content-length", "transfer-encoding", "connection", "content-encoding"}
            for key, value in response.headers.items():
                if key.lower() not in skip:
                    self.send_header(key, value)
            self.send_header("content-length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        do_GET = do_POST = do_DELETE = _serve

        def log_message(self, format, *args) -> None:  # noqa: A002  (the base class's name)
            pass

    return _Adapter


@contextlib.contextmanager
def serve(handler: Handler) -> Iterator[str]:
    """Yield the base URL (``http://127.0.0.1:PORT``) of ``handler`` served on a free loopback port."""
    server = ThreadingHTTPServer(("127.0.0.1", 0), _http_handler(handler))
    server.daemon_threads = True
    url = f"http://127.0.0.1:{server.server_address[1]}"
    if hasattr(handler, "base_url"):  # a FakeMessagesAPI: its batch results URLs must point here
        handler.base_url = url
    thread = threading.Thread(target=server.serve_forever, name="fake-anthropic", daemon=True)
    thread.start()
    try:
        yield url
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)
