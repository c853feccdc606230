"""The avatar page and its package over HTTP: mounted on ``task=serve``'s app, or alone.

Why its own routes: the page (``page/avatar.html``, ``page/avatar.js``) and a package folder
are static, but a package comes from a user, so only the files its verified manifest names
(plus the manifest and its signature) are served: no request can name a path outside the
folder, and a package that fails :func:`read_package` (or, signed, :func:`verify_package`) is
refused at start, in one line. The page checks it all again: it trusts no server either.
"""

from __future__ import annotations

import contextlib
import json
import threading
from pathlib import Path
from typing import Callable, Iterator, Optional

from aiohttp import web

from framework.inference.web.package import MANIFEST, SIGNATURE, read_package
from framework.inference.web.provenance import verify_package

PAGE_DIR = Path(__file__).with_name("page")


def page_routes(package: Optional["str | Path"], page_config: Optional[dict] = None
                ) -> Callable[[web.Application], None]:
    """What adds ``/avatar`` (the page), its scripts and ``/avatar/package/<file>`` to an app;
    ``package`` is checked now (None: the page says it has none)."""
    files = {}
    if package is not None:
        folder = Path(package)
        package = read_package(folder)  # refused here, in one line, not on a page
        if "consent" in package.manifest or (folder / SIGNATURE).exists():
            verify_package(folder)
        names = [MANIFEST, SIGNATURE] + [f"{n}.bin" for n in package.manifest["files"]]
        files = {n: folder / n for n in names if (folder / n).is_file()}
    config = json.dumps({"package": "package/" if files else None, **(page_config or {})})

    async def page(request):
        html = (PAGE_DIR / "avatar.html").read_text().replace(
            "{{config}}", config.replace("<", "\\u003c"))
        return web.Response(text=html, content_type="text/html")

    async def script(request):
        name = request.match_info["name"]
        if name not in ("avatar.js", "codes.js"):
            raise web.HTTPNotFound(reason="not a script of the avatar page")
        return web.FileResponse(PAGE_DIR / name, headers={"Content-Type": "text/javascript"})

    async def package_file(request):
        path = files.get(request.match_info["name"])
        if path is None:
            raise web.HTTPNotFound(reason="not a file of this avatar package")
        return web.FileResponse(path, headers={"Cache-Control": "no-store"})

    def add(app: web.Application) -> None:
        app.router.add_get("/avatar", page)
        app.router.add_get("/avatar/{name:[a-z]+\\.js}", script)
        app.router.add_get("/avatar/package/{name}", package_file)

    return add


@contextlib.contextmanager
def serving(package: "str | Path", host: str = "127.0.0.1",
            page_config: Optional[dict] = None, app: Optional[web.Application] = None,
            loop=None) -> Iterator[str]:
    """The page and ``package`` served on a free port in a thread (on ``app``, e.g. a
    relay's, whose ``loop`` it runs on); yields the page's URL."""
    import asyncio

    loop = loop or asyncio.new_event_loop()
    app = app or web.Application()
    page_routes(package, page_config)(app)
    runner = web.AppRunner(app, access_log=None)
    loop.run_until_complete(runner.setup())
    site = web.TCPSite(runner, host, 0)
    loop.run_until_complete(site.start())
    port = runner.addresses[0][1]
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    try:
        yield f"http://{host}:{port}/avatar"
    finally:
        asyncio.run_coroutine_threadsafe(_shut(runner), loop).result(10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)
        loop.close()


async def _shut(runner) -> None:
    """The site, then every task left on the loop (aiortc's ICE consent checks among them)."""
    import asyncio

    await runner.cleanup()
    tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
