"""Small file helpers shared by the report and campaign writers."""

from __future__ import annotations

import os
from pathlib import Path


def write_text_atomic(path: Path, text: str) -> Path:
    """Write ``text`` as UTF-8 (whatever the locale) to ``path`` through a temporary file and
    a rename, so that a reader never sees half a file.  An ``OSError`` names ``path``, the
    file the caller asked for, not the temporary one."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    finally:
        tmp.unlink(missing_ok=True)  # only left when the write failed
    return path
