"""The physician's browser UI, served by the daemon.

Plain ES modules and CSS in ``static/``: no CDN and no build step, so the station works
offline. The daemon serves ``STATIC_DIR / "index.html"`` at ``/`` and the folder at
``/static/``.
"""

from __future__ import annotations

from pathlib import Path

STATIC_DIR: Path = Path(__file__).resolve().parent / "static"
"""The folder of the UI's files (index.html, the modules, style.css)."""

INDEX_HTML: Path = STATIC_DIR / "index.html"
"""The page served at ``/``."""
