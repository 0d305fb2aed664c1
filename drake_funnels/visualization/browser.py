"""Screenshots of written pages in a real headless browser (Chromium), and the commands a
page holds, for checking what a user's browser will show.

    png = screenshot("out/scene.html", "out/scene.png", size=(1200, 360))
    commands = page_commands(Path("out/scene.html").read_text())   # needs msgpack

Without a GPU, WebGL runs on SwiftShader (``--use-angle=swiftshader``). The browser is the
first of :data:`BROWSERS` on the PATH (Debian: ``apt-get install chromium``).
"""

from __future__ import annotations

import base64
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
#: Headless, software WebGL, and no background connections (a closed network refuses them).
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--hide-scrollbars",
)
_COMMAND = re.compile(r"data:application/octet-binary;base64,([A-Za-z0-9+/=]+)")


def find_browser() -> str | None:
    """The path of the first browser of :data:`BROWSERS` found, else None."""
    return next((shutil.which(b) for b in BROWSERS if shutil.which(b)), None)


def screenshot(
    html: str | Path,
    png: str | Path,
    *,
    size: tuple[int, int] = (1200, 600),
    wait_ms: int = 5000,
    browser: str | None = None,
    timeout_s: float = 120.0,
) -> Path:
    """Opens ``html`` in the headless browser at ``size`` (width, height) [px], lets
    ``wait_ms`` of the page's (virtual) time pass, and writes the screenshot to ``png``."""
    browser = browser or find_browser()
    if browser is None:
        raise FileNotFoundError(
            f"no browser found (looked for {', '.join(BROWSERS)}); on Debian: apt-get install "
            "chromium"
        )
    html, png = Path(html).resolve(), Path(png).resolve()
    if not html.is_file():
        raise FileNotFoundError(f"no page at {html}")
    png.parent.mkdir(parents=True, exist_ok=True)
    png.unlink(missing_ok=True)
    with tempfile.TemporaryDirectory() as profile:
        result = subprocess.run(
            [
                browser,
                *FLAGS,
                f"--user-data-dir={profile}",
                f"--window-size={int(size[0])},{int(size[1])}",
                f"--virtual-time-budget={int(wait_ms)}",
                f"--screenshot={png}",
                html.as_uri(),
            ],
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
    if not png.is_file():
        raise RuntimeError(
            f"{browser} wrote no screenshot of {html} (exit {result.returncode}): "
            f"{result.stderr[-2000:]}"
        )
    return png


def page_commands(html: str) -> list[dict]:
    """The Meshcat commands a ``StaticHtml`` page replays when it loads (set_object,
    set_transform, set_property, set_animation, ...), decoded from their msgpack."""
    # msgpack only for reading pages back (the tests); writing a page needs none
    import msgpack

    return [
        msgpack.unpackb(base64.b64decode(data), strict_map_key=False)
        for data in _COMMAND.findall(html)
    ]
