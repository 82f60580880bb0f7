"""Headless Chromium with no network, for three.js's own evaluation of an exported body and
the report viewer's screenshot.

Playwright drives the system's Chromium (Debian's ``chromium``; Playwright cannot download a
browser here). Every request the page makes is answered from a table of local files under a
made-up origin, and any other request is aborted and recorded, so a page that needs the network
shows it. WebGL runs on SwiftShader (software), so no GPU is needed.

Shapes: V vertices, n frames. Metres, seconds.
"""
from __future__ import annotations

import contextlib
import mimetypes
import os
import shutil
from importlib import resources
from pathlib import Path
from typing import Iterator

import numpy as np

from scanfit.errors import ScanfitError

ORIGIN = "http://scanfit.invalid"
_CHROMIUM = ("chromium", "chromium-browser", "google-chrome")
_WEBGL_ARGS = ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]
_CHECK_PAGE = """<!doctype html><html><head><meta charset="utf-8">
<script src="three.bundle.js"></script><script src="evaluate.js"></script></head><body></body></html>"""


def viewer_asset(name: str) -> Path:
    """A file of ``scanfit.pipeline.viewer`` (the three.js bundle, the page scripts); the bundle
    is made by ``scripts/install.sh`` from the npm ``three`` package."""
    path = Path(str(resources.files("scanfit.pipeline") / "viewer" / name))
    if not path.is_file():
        raise ScanfitError(f"{path}: missing; run 'bash scripts/install.sh' (it bundles three.js with npm)")
    return path


def chromium_executable() -> str:
    """The system Chromium (``SCANFIT_CHROMIUM`` or the first of chromium, chromium-browser,
    google-chrome on PATH)."""
    found = os.environ.get("SCANFIT_CHROMIUM") or next(filter(None, map(shutil.which, _CHROMIUM)), None)
    if not found:
        raise ScanfitError("no Chromium found (install Debian's 'chromium' or set SCANFIT_CHROMIUM)")
    return found


@contextlib.contextmanager
def offline_page(files: dict[str, str | os.PathLike | bytes], width: int = 800,
                 height: int = 600) -> Iterator[tuple[object, list[str]]]:
    """A Playwright page whose only reachable URLs are ``ORIGIN/<name>`` for the names of
    ``files`` (a path or the bytes to serve); yields (page, blocked URLs). Page errors raise;
    without Playwright (a test dependency) a ScanfitError says so."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise ScanfitError("the headless-browser check needs Playwright for Python "
                           "(pip install playwright, or scripts/install.sh --dev)") from None

    blocked: list[str] = []
    errors: list[str] = []

    def serve(route) -> None:
        url = route.request.url
        name = url[len(ORIGIN) + 1:].split("?")[0] if url.startswith(ORIGIN + "/") else None
        if name not in files:
            blocked.append(url)
            route.abort()
            return
        body = files[name]
        data = body if isinstance(body, bytes) else Path(body).read_bytes()
        kind = mimetypes.guess_type(name)[0] or "application/octet-stream"
        route.fulfill(status=200, body=data, content_type=kind)

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium_executable(), args=_WEBGL_ARGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.route("**/*", serve)
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            yield page, blocked
            if errors:
                raise ScanfitError(f"browser: page error: {errors[0]}")
        finally:
            browser.close()


def three_vertices(model_file: str | os.PathLike, times: list[float], zero_morphs: bool = False,
                   all_sets: bool = False) -> tuple[np.ndarray, dict]:
    """Vertices (n, V, 3) three.js computes for the glTF/GLB ``model_file`` at animation
    ``times`` (s), with the morph weights zeroed or not, blending three.js's four influences or
    every ``JOINTS_n`` set; and what three.js read (vertices, joints, targets, sets, duration)."""
    name = "body" + Path(model_file).suffix.lower()
    files = {"check.html": _CHECK_PAGE.encode(), "three.bundle.js": viewer_asset("three.bundle.js"),
             "evaluate.js": viewer_asset("evaluate.js"), name: model_file}
    with offline_page(files) as (page, blocked):
        page.goto(f"{ORIGIN}/check.html")
        info = page.evaluate("url => scanfitLoad(url)", f"{ORIGIN}/{name}")
        frames = [page.evaluate("([t, z, a]) => scanfitVertices(t, z, a)", [float(t), zero_morphs, all_sets])
                  for t in times]
    if blocked:
        raise ScanfitError(f"browser: the page asked for {blocked[0]} (it must need no network)")
    return np.asarray(frames, dtype=np.float64).reshape(len(times), -1, 3), info
