"""How ``task=serve``'s door says no: one line (docs/robustness.md), whoever refuses -- a
handler, or aiohttp itself before any handler runs (:class:`OneLineRunner`)."""

from __future__ import annotations

from aiohttp import web
from aiohttp.web_protocol import RequestHandler

#: aiohttp's limits, set here so the one-line answer can name them: a request line, or a
#: header line, over this many bytes is refused
MAX_LINE = 8190


def one_line(status: int, message: str):
    """An aiohttp error response whose body is one line (docs/robustness.md)."""
    return web.Response(status=status, text=f"roundtable: error: {message}\n")


@web.middleware
async def one_line_errors(request, handler):
    """aiohttp's HTTP errors raised in routing or a handler (404, 405, 413, ...) in one line."""
    try:
        return await handler(request)
    except web.HTTPException as err:
        return one_line(err.status, err.reason.lower())


def unusable_sdp(where: str, err: Exception):
    """The 400 for an SDP that aiortc refused (its parser fails in many ways; none may crash
    the server): the exception's type and first line."""
    reason = (str(err).splitlines() or [""])[0][:200]
    return one_line(400, f"{where}: the SDP cannot be used ({type(err).__name__}"
                         f"{': ' + reason if reason else ''})")


class _OneLineHandler(RequestHandler):
    """aiohttp's connection handler, answering what it refuses itself (a request or header
    line over :data:`MAX_LINE`, a bad chunk size, TLS on the HTTP port) with the server's one
    line, logged as one line, instead of its plain-text page and a traceback."""

    def handle_error(self, request, status=500, exc=None, message=None):
        if request.writer.output_size > 0 or status >= 500:
            # a broken connection aiohttp handles; a bug: its traceback stays in the log
            response = super().handle_error(request, status, exc, message)
            return _closing(one_line(status, "internal error (a bug; the server's log has its "
                                             "traceback)")) if status >= 500 else response
        raw = str(message or exc or "")
        text = (raw.strip().splitlines() or [""])[0].rstrip(": ")[:160] or f"HTTP {status}"
        if "HTTPS" in raw or "\\x16\\x03" in raw:  # a TLS ClientHello
            text = "this port speaks HTTP, not TLS: open http://, not https://"
        elif type(exc).__name__ == "LineTooLong":
            text = f"a request or header line over {MAX_LINE} bytes"
        self.logger.info("refused a request from %s: %s", request.remote, text)
        return _closing(one_line(status, f"the request cannot be read: {text}"))


def _closing(response: web.Response) -> web.Response:
    response.force_close()  # as aiohttp's: the connection's state is unknown after an error
    return response


class _OneLineServer(web.Server):
    def __call__(self) -> RequestHandler:
        return _OneLineHandler(self, loop=self._loop, **self._kwargs)


class OneLineRunner(web.AppRunner):
    """``web.AppRunner`` whose connections answer aiohttp's own refusals in one line, with the
    limits set explicitly (docs/robustness.md)."""

    def __init__(self, app: web.Application, **kwargs):
        super().__init__(app, max_line_size=MAX_LINE, max_field_size=MAX_LINE, **kwargs)

    async def _make_server(self) -> web.Server:
        server = await super()._make_server()
        server.__class__ = _OneLineServer  # the same server; its connections' handler is ours
        return server
