"""Screenshot an HTML report with headless Chromium, offline (no network, fresh profile).

    python scripts/screenshot.py out/demo/report.html --out out/demo/report.png [--size 1280,2000]

Exit code 0 and the PNG path on success; 2 with one ``error:`` line when Chromium is missing,
fails, or writes an image that is blank (a single colour).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--hide-scrollbars", "--mute-audio")


class ScreenshotError(RuntimeError):
    pass


def chromium_path() -> str | None:
    """The Chromium binary, or None when it is not installed."""
    if Path(CHROMIUM).is_file():
        return CHROMIUM
    return shutil.which("chromium") or shutil.which("chromium-browser")


def screenshot(html: str | Path, png: str | Path, size: tuple[int, int] = (1280, 2000), timeout_s: float = 120) -> Path:
    """Render ``html`` (a local file) to ``png``; ScreenshotError when that does not work."""
    html, png = Path(html).resolve(), Path(png).resolve()
    if not html.is_file():
        raise ScreenshotError(f"{html}: no such file")
    exe = chromium_path()
    if exe is None:
        raise ScreenshotError(f"Chromium not found ({CHROMIUM}); install it with `apt-get install chromium`")
    png.parent.mkdir(parents=True, exist_ok=True)
    if png.exists():
        png.unlink()
    with tempfile.TemporaryDirectory(prefix="meshloc-chromium-") as profile:
        cmd = [exe, *FLAGS, f"--user-data-dir={profile}", f"--screenshot={png}",
               f"--window-size={size[0]},{size[1]}", html.as_uri()]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise ScreenshotError(f"Chromium did not finish within {timeout_s:g} s") from None
    if not png.is_file():
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        raise ScreenshotError(f"Chromium wrote no screenshot (exit {proc.returncode}): {' | '.join(tail)}")
    if is_blank(png):
        raise ScreenshotError(f"{png}: the screenshot is blank (one colour)")
    return png


def is_blank(png: str | Path) -> bool:
    """Whether an image is a single colour (what a page that failed to render looks like)."""
    import numpy as np
    from PIL import Image

    a = np.asarray(Image.open(png).convert("RGB"))
    return bool(a.size == 0 or (a == a.reshape(-1, 3)[0]).all())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("html", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="PNG to write (default: beside the HTML)")
    ap.add_argument("--size", default="1280,2000", help="window width,height in pixels")
    args = ap.parse_args(argv)
    try:
        w, h = (int(v) for v in args.size.split(","))
    except ValueError:
        print(f"error: --size must be width,height, got {args.size!r}", file=sys.stderr)
        return 2
    try:
        out = screenshot(args.html, args.out or args.html.with_suffix(".png"), (w, h))
    except ScreenshotError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
