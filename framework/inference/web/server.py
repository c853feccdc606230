"""The avatar page and the table's packages over HTTP: mounted on ``task=serve``'s app, or alone.

Why its own routes: the page (``page/avatar.html``, its modules :data:`PAGE_SCRIPTS` and the
vendored ONNX Runtime Web, :data:`VENDORED`) is static, but packages come from users, so only
the files a verified manifest names (plus the
manifest and its signature) are served, each under its participant's name: no request can name
a path outside a package folder, and a package that fails :func:`read_package` (or, signed,
:func:`verify_package`) is refused at start, in one line. The page checks it all again: it
trusts no server either.

A *table* is what ``serve.web_package`` names: one package folder (one participant, named by
the folder) or a folder of package folders (one participant each, named by its folder, at
most :data:`MAX_PARTICIPANTS`). The signed packages' keys are the call's roster: the relay
admits those names and checks their key grants with those keys (relay.py).
"""

from __future__ import annotations

import contextlib
import json
import re
import secrets
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Optional, Sequence

from aiohttp import web

from framework.core.errors import InputError
from framework.data.models import FACE_LANDMARKER, packaged_model
from framework.inference.web.package import MANIFEST, SIGNATURE, read_package
from framework.inference.web.provenance import verify_package
from framework.inference.door import OneLineRunner
from framework.inference.web.relay import Relay

PAGE_DIR = Path(__file__).with_name("page")
#: the page's own modules
PAGE_SCRIPTS = frozenset(("avatar.js", "codes.js", "package.js", "deformer.js", "splats.js",
                          "webgl.js", "pose.js", "sender.js"))
#: the pinned JavaScript builds the page imports (web/vendor.py put them there), by name
VENDOR_DIR = PAGE_DIR / "vendor"
VENDORED = {name: {**item, "type": "application/wasm" if name.endswith(".wasm")
                   else "text/javascript"}
            for name, item in json.loads((VENDOR_DIR / "vendor.json").read_text()).items()}
#: the page draws one canvas per remote participant (avatar.html says why)
MAX_PARTICIPANTS = 8
_NAME = re.compile(r"[A-Za-z0-9_.-]{1,64}")


@dataclass(frozen=True)
class Guest:
    """One participant's verified package: its servable files and its owner's key (hex; None
    for an unsigned package, which is shown but cannot join a call)."""

    name: str
    files: Dict[str, Path]
    key: Optional[str]


def _guest(folder: Path) -> Guest:
    if not _NAME.fullmatch(folder.name):
        raise InputError(f"web package {folder}: a participant's folder name is letters, "
                         "digits, '_', '.' or '-' (it names them in URLs and the roster)")
    package = read_package(folder)  # refused here, in one line, not on a page
    key = None
    if "consent" in package.manifest or (folder / SIGNATURE).exists():
        key = verify_package(folder)[1]["public_key"]
    names = [MANIFEST, SIGNATURE] + [f"{n}.bin" for n in package.manifest["files"]]
    return Guest(folder.name, {n: folder / n for n in names if (folder / n).is_file()}, key)


def read_table(folder: "str | Path") -> List[Guest]:
    """The participants of a table folder (module docstring), each package verified."""
    folder = Path(folder)
    if (folder / MANIFEST).exists() or not folder.is_dir():
        return [_guest(folder)]
    seats = sorted(p for p in folder.iterdir() if (p / MANIFEST).is_file())
    if not seats:
        raise InputError(f"web package {folder}: no {MANIFEST}, and no participant folders "
                         f"holding one")
    if len(seats) > MAX_PARTICIPANTS:
        raise InputError(f"web package {folder}: {len(seats)} participants; a table seats "
                         f"{MAX_PARTICIPANTS} at most")
    return [_guest(p) for p in seats]


def roster_of(guests: Sequence[Guest]) -> Dict[str, str]:
    """Participant name -> the key that signed their package (signed packages only)."""
    return {g.name: g.key for g in guests if g.key is not None}


def page_cameras(names: Sequence[str], render_opts, size: int) -> Dict[str, dict]:
    """Each participant's view from the viewer's seat (seat 0): the ``k``-th at seat ``k + 1``
    (as ``stream.views`` numbers them) of the round table of ``render.*`` (radius, height,
    fov), grown to ``len(names) + 1`` seats when ``render.seats`` has fewer: the table's size
    follows from who sits at it (issue 32: a table of 5 at the default 6 seats crashed)."""
    from framework.geometry.cameras import table_seats

    table = table_seats(render_opts, size, len(names) + 1)
    return {name: {"K": table[k][0].tolist(), "camToHead": table[k][1].tolist(),
                   "size": size} for k, name in enumerate(names)}


def page_routes(guests: Sequence[Guest], page_config: Optional[dict] = None
                ) -> Callable[[web.Application], None]:
    """What adds ``/avatar`` (the page), its scripts and ``/avatar/package/<name>/<file>`` to
    an app. The page is told the participants and (unless ``page_config`` names one) the
    roster; ``?me=<name>`` in the page's URL is who it joins a call as."""
    files = {g.name: g.files for g in guests}
    config = {"participants": [{"name": g.name, "package": f"package/{g.name}/"}
                               for g in guests],
              "roster": roster_of(guests), **(page_config or {})}

    async def page(request):
        shown = json.dumps({**config, "me": request.query.get("me", config.get("me"))})
        html = (PAGE_DIR / "avatar.html").read_text().replace(
            "{{config}}", shown.replace("<", "\\u003c"))
        return web.Response(text=html, content_type="text/html")

    async def script(request):
        name = request.match_info["name"]
        if name not in PAGE_SCRIPTS:
            raise web.HTTPNotFound(reason="not a script of the avatar page")
        return web.FileResponse(PAGE_DIR / name, headers={"Content-Type": "text/javascript"})

    async def model(request):  # the landmarker a page joining with its camera runs
        return web.Response(body=packaged_model(FACE_LANDMARKER)[1],
                            headers={"Content-Type": "application/octet-stream",
                                     "Cache-Control": "max-age=86400"})

    async def vendored(request):
        item = VENDORED.get(request.match_info["name"])
        if item is None:
            raise web.HTTPNotFound(reason="not a vendored file of the avatar page")
        body = (VENDOR_DIR / item["stored"]).read_bytes()
        headers = {"Content-Type": item["type"], "Cache-Control": "max-age=86400"}
        if item["stored"].endswith(".gz"):
            headers["Content-Encoding"] = "gzip"
        return web.Response(body=body, headers=headers)

    async def package_file(request):
        path = files.get(request.match_info["who"], {}).get(request.match_info["name"])
        if path is None:
            raise web.HTTPNotFound(reason="not a file of this table's avatar packages")
        return web.FileResponse(path, headers={"Cache-Control": "no-store"})

    def add(app: web.Application) -> None:
        app.router.add_get("/avatar", page)
        app.router.add_get("/avatar/{name:[a-z]+\\.js}", script)
        app.router.add_get("/avatar/vendor/{name}", vendored)
        app.router.add_get(f"/avatar/model/{FACE_LANDMARKER}", model)
        app.router.add_get("/avatar/package/{who}/{name}", package_file)

    return add


def call_routes(guests: Sequence[Guest], relay: bool, size: int, render_opts,
                log: Callable[[str], None] = print, pose: Optional[dict] = None
                ) -> Callable[[web.Application], None]:
    """``task=serve``'s browser path (``serve.web_package``, ``serve.relay``): the page with
    every participant of the table ``guests`` (:func:`read_table`) at its seat of
    ``render.*``'s table, and with ``relay`` the call's relay on the same app (``POST
    /join``; a fresh call id per start, so no grant outlives its call); ``pose``: the live
    estimate's camera fields (``live.live_pose_fields``), which a page joining with its
    camera uses."""
    config = {"cameras": page_cameras([g.name for g in guests], render_opts, size),
              "pose": pose}
    adds = []
    if relay:
        call = Relay(f"call-{secrets.token_hex(6)}", roster_of(guests), log)
        config["call"] = call.call
        adds.append(call.routes)
    adds.append(page_routes(guests, config))

    def add_all(app: web.Application) -> None:
        for add in adds:
            add(app)

    return add_all


def participant_urls(url: str, guests: Sequence[Guest], relay: bool,
                     me: Optional[str]) -> List[str]:
    """What task=serve prints beside the video path's ``url`` (``http://host:port/``, its
    token kept): each participant's page, and how each one not sending from the host
    (``me``) joins the relayed call."""
    base, _, query = url.partition("?")
    lines = [f"page of {g.name}: {base}avatar?{query + '&' if query else ''}me={g.name}"
             for g in guests]
    lines += [f"{g.name} joins: python -m framework.run task=join join.url={url} "
              f"join.me={g.name} join.key=<{g.name}'s signing key> avatar=<{g.name}'s "
              "avatar> stream.source=0" for g in guests if relay and g.key and g.name != me]
    return lines


@contextlib.contextmanager
def serving(package: "str | Path", host: str = "127.0.0.1",
            page_config: Optional[dict] = None, app: Optional[web.Application] = None,
            loop=None) -> Iterator[str]:
    """The page and the table ``package`` served on a free port in a thread (on ``app``,
    e.g. a relay's, whose ``loop`` it runs on); yields the page's URL."""
    import asyncio

    loop = loop or asyncio.new_event_loop()
    app = app or web.Application()
    page_routes(read_table(package), page_config)(app)
    runner = OneLineRunner(app, access_log=None)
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
