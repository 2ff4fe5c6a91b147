"""Reading input files with the one-line errors of :mod:`ibmvs.errors`."""
from __future__ import annotations

from pathlib import Path

from ibmvs.errors import InputError


def read_bytes(path: Path) -> bytes:
    """The whole file; ``InputError`` naming the file when it is missing or unreadable."""
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a file") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read the file ({e.strerror or e})") from None
