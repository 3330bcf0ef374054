"""Output paths checked before any work starts, so that no job runs for an
hour and then fails on its output, and no output replaces an input.

Policy (README.md, Errors): `--out` never names an input (nor a folder where a
file is wanted); its folder must be writable; `simulate` refuses an existing
result unless `--overwrite` (a batch result is the expensive product; the
cheap derived files of preprocess, render, export are replaced, and the
command says so).
"""
from __future__ import annotations

import errno
import os
import tempfile
from typing import Iterable

from .errors import InputError


def same_file(a: str, b: str) -> bool:
    """True when the two paths name one file (or would: the same real path)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def writable_folder(folder: str) -> None:
    """InputError unless files can be created in `folder` (or in the existing
    ancestor it would be made in). Tries it: permission bits do not stop root,
    a read-only file system does."""
    probe = os.path.abspath(folder)
    while not os.path.exists(probe):
        parent = os.path.dirname(probe)
        if parent == probe:
            break
        probe = parent
    if not os.path.isdir(probe):
        raise InputError(f"cannot write in {folder}: {probe} is a file, not a folder")
    try:
        fd, tmp = tempfile.mkstemp(dir=probe, prefix=".facepetsc-write-test-")
    except OSError as exc:
        reason = "read-only file system" if exc.errno == errno.EROFS else (exc.strerror or str(exc))
        raise InputError(f"cannot write in {probe}: {reason}") from None
    os.close(fd)
    os.remove(tmp)


def check_output(path: str, inputs: Iterable[str] = (), suffixes: Iterable[str] | None = None,
                 also: Iterable[str] = (), what: str = "--out", folder_ok: bool = False) -> None:
    """InputError (one line) for an output path that cannot be written as asked.

    inputs: paths the command reads (the output must not be one of them);
    suffixes: the extensions allowed (lower case, with the dot);
    also: other files the command writes beside `path` (e.g. `.partial`, `.xdmf`),
    held to the same rules; folder_ok: `path` may be an existing folder."""
    path = os.fspath(path)
    if not path:
        raise InputError(f"{what}: empty path")
    if suffixes is not None:
        suffixes = tuple(suffixes)
        ext = os.path.splitext(path)[1].lower()
        if ext not in suffixes:
            raise InputError(f"{what} {path}: unsupported file type {ext or '(none)'!r}; "
                             f"use one of {', '.join(suffixes)}")
    targets = [path, *also]
    for target in targets:
        if os.path.isdir(target) and not (folder_ok and target == path):
            raise InputError(f"{what} {target} is an existing folder; give a file name")
        for source in inputs:
            if source and os.path.exists(source) and same_file(target, source):
                raise InputError(f"{what} {target} is an input of this command; write the output elsewhere")
    folder = path if (folder_ok and os.path.isdir(path)) else os.path.dirname(os.path.abspath(path))
    writable_folder(folder)
