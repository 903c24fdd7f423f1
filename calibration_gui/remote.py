"""The app beyond loopback, behind a token: a proxy on the address asked for that forwards to the app on 127.0.0.1
only the requests that carry the token.

The app changes a running pipeline and has no access control of its own, so viser itself stays on loopback. The
proxy accepts a request whose URL holds `?token=...` (the URL printed once at start), answers it with a cookie, and
from then on accepts the requests and the websocket that carry the cookie; anything else gets 403.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import secrets
import threading
import urllib.error
import urllib.parse
import urllib.request

from websockets.asyncio.client import connect
from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

COOKIE = "hammer_app_token"


def new_token() -> str:
    return secrets.token_urlsafe(18)


class TokenProxy:
    """Serves host:port, forwarding authorised HTTP requests and websockets to the app at 127.0.0.1:`app_port`."""

    def __init__(self, host: str, port: int, app_port: int, token: str) -> None:
        self.host, self.app_port, self.token = host, app_port, token
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.port = port
        self._thread = threading.Thread(target=self._serve_forever, name="app-token-proxy", daemon=True)
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None:
            raise self._error

    @property
    def url(self) -> str:
        """The address to open, token included (print it once)."""
        return f"http://{self.host}:{self.port}/?token={self.token}"

    def _authorised(self, request: Request) -> tuple[bool, bool]:
        """(allowed, by the URL's token): the URL's token or the cookie must match."""
        query = urllib.parse.parse_qs(urllib.parse.urlsplit(request.path).query)
        if any(hmac.compare_digest(t, self.token) for t in query.get("token", [])):
            return True, True
        cookies = "; ".join(request.headers.get_all("Cookie"))
        for part in cookies.split(";"):
            name, _, value = part.strip().partition("=")
            if name == COOKIE and hmac.compare_digest(value, self.token):
                return True, False
        return False, False

    async def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        allowed, by_url = self._authorised(request)
        if not allowed:
            return connection.respond(http.HTTPStatus.FORBIDDEN, "This app needs the token of the URL it printed.\n")
        if request.headers.get("Upgrade", "").lower() == "websocket":
            return None  # the handshake goes on; `_relay` forwards it
        response = await asyncio.to_thread(self._forward_http, request)
        if by_url:
            response.headers["Set-Cookie"] = f"{COOKIE}={self.token}; HttpOnly; SameSite=Strict; Path=/"
        return response

    def _forward_http(self, request: Request) -> Response:
        path = urllib.parse.urlsplit(request.path)
        query = urllib.parse.urlencode([(k, v) for k, v in urllib.parse.parse_qsl(path.query) if k != "token"])
        url = f"http://127.0.0.1:{self.app_port}{path.path}" + (f"?{query}" if query else "")
        forwarded = {k: v for k, v in request.headers.raw_items() if k.lower() in ("accept", "accept-encoding")}
        try:
            with urllib.request.urlopen(urllib.request.Request(url, headers=forwarded), timeout=30) as answer:
                status, body, headers = answer.status, answer.read(), answer.headers
        except urllib.error.HTTPError as e:
            status, body, headers = e.code, e.read(), e.headers
        kept = Headers((k, v) for k, v in headers.items() if k.lower() in ("content-type", "content-encoding"))
        kept["Content-Length"] = str(len(body))
        return Response(status, http.HTTPStatus(status).phrase, kept, body)

    async def _relay(self, browser: ServerConnection) -> None:
        protocols = [browser.subprotocol] if browser.subprotocol else None
        url = f"ws://127.0.0.1:{self.app_port}"
        async with connect(url, subprotocols=protocols, max_size=None, compression=None) as app:

            async def pump(source, sink) -> None:
                try:
                    async for message in source:
                        await sink.send(message)
                except ConnectionClosed:
                    pass
                finally:
                    await sink.close()

            await asyncio.gather(pump(browser, app), pump(app, browser))

    def _serve_forever(self) -> None:
        asyncio.set_event_loop(self._loop)

        async def main() -> None:
            self._stop = asyncio.Event()
            async with serve(
                self._relay,
                self.host,
                self.port,
                process_request=self._process_request,
                select_subprotocol=lambda _, offered: next((p for p in offered if p.startswith("viser-v")), None),
                max_size=None,
                compression=None,
            ) as server:
                self.port = next(iter(server.sockets)).getsockname()[1]
                self._ready.set()
                await self._stop.wait()

        try:
            self._loop.run_until_complete(main())
        except BaseException as e:  # reported to the constructor, which raises it
            self._error = e
            self._ready.set()

    def stop(self) -> None:
        if self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)
