"""What the browser tests share besides fixtures: is a browser here, and saving screenshots for the README."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]
# The README's screenshots are made by these tests: MRI3D_SCREENSHOTS=docs/screenshots writes them there; by
# default they go to a temporary folder, so a test run leaves the work tree as it was.
SCREENSHOTS = Path(os.environ.get("MRI3D_SCREENSHOTS") or Path(tempfile.gettempdir()) / "mri3d-screenshots")


def browser_missing() -> str | None:
    """Why the browser tests cannot run here, or None."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "needs Playwright for Python (pip install playwright; the test extra has it)"
    if not CHROMIUM.exists():
        return "needs Debian's chromium at /usr/bin/chromium (apt-get install chromium)"
    return None


def save_screenshot(page, name: str, max_bytes: int = 300_000) -> Path:
    """SCREENSHOTS/NAME.png, reduced to a palette image when the full-colour PNG is too big."""
    import io

    from PIL import Image

    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    png = page.screenshot(type="png")
    if len(png) > max_bytes:  # a palette image (octree keeps the few coloured marks the median cut loses)
        image = Image.open(io.BytesIO(png)).convert("RGB")
        for colors in (256, 128, 64):
            buf = io.BytesIO()
            image.quantize(colors=colors, method=Image.Quantize.FASTOCTREE).save(buf, format="PNG", optimize=True)
            if buf.tell() <= max_bytes:
                break
        png = buf.getvalue()
    path.write_bytes(png)
    return path
