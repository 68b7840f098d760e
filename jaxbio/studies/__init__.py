"""Studies: complete analyses configured by a TOML file and run by ``jaxbio run``.

Each study module defines ``SCHEMA`` (a :class:`jaxbio.config.Table` describing its TOML
file) and ``run(config, out_dir, progress)`` that writes an output folder and returns a
summary dict. :data:`STUDIES` maps the ``[study] kind`` of a configuration to its module.

:func:`atomic_output_dir` is the shared way to write an output folder: everything goes to a
temporary folder next to the target, which replaces the target only when the study has
finished, so an interrupted run never leaves a half-written folder behind.
"""

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from . import seat_vibration, seated_push

__all__ = ["STUDIES", "OutputExistsError", "atomic_output_dir"]

STUDIES = {"seated_push": seated_push, "seat_vibration": seat_vibration}
"""Study kind -> module with ``SCHEMA`` and ``run``."""


class OutputExistsError(FileExistsError):
    """The output folder exists and is not empty (and overwriting was not asked for)."""


@contextlib.contextmanager
def atomic_output_dir(target: str | os.PathLike, *, overwrite: bool = False):
    """Yield a temporary folder that replaces ``target`` when the block succeeds.

    The temporary folder is created next to ``target`` (same file system, so the final
    rename is atomic). On success the previous ``target`` (if any) is moved aside, the new
    folder renamed into place and the old one removed; on an exception the temporary folder
    is deleted and ``target`` is left as it was.

    Args:
        target: the output folder.
        overwrite: replace a non-empty ``target``; otherwise refuse.

    Raises:
        OutputExistsError: if ``target`` exists, is not empty and ``overwrite`` is False
            (raised before anything is written).
        NotADirectoryError: if ``target`` exists and is a file.
    """
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise NotADirectoryError(f"output path {str(target)!r} exists and is not a folder")
    if target.is_dir() and any(target.iterdir()) and not overwrite:
        raise OutputExistsError(
            f"output folder {str(target)!r} exists and is not empty; choose another folder "
            "or pass --overwrite to replace it"
        )
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if target.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
        os.replace(target, old / "previous")
    os.replace(tmp, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
