"""The system Chromium the browser checks drive through Playwright (``playwright install`` is
never used: it downloads a browser of its own)."""
from __future__ import annotations

import shutil


def chromium() -> str | None:
    """The path of a Chromium / Chrome executable on PATH, or None (Debian: apt-get install chromium)."""
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        p = shutil.which(name)
        if p:
            return p
    return None
