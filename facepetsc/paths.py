"""The one output policy (README.md, Errors: "Files are never lost"), for every
command that writes a file, checked before any work starts, so that no job
runs for an hour and then fails on its output, and no output replaces an input:

1. the output is not one of the command's inputs (nor is any file it writes
   beside it: `.partial`, `.xdmf`, `.lock`, ...), by real path / same inode;
   nor an existing folder where a file is wanted;
2. its folder already exists and is writable: facepetsc never creates a
   missing folder (a typing error in `--out` is refused, not honoured);
3. an exclusive lock on `<out>.lock` (results.OutputLock) for the life of the
   write: a second job on the same output is refused, never interleaved, and
   a job's clean-up removes only files it wrote itself (OutputClaim);
4. an atomic finish: written to a temporary name beside the output and renamed
   onto it when complete (schema.atomic_path; simulate's `<out>.partial`), so
   a failure leaves nothing half-written and an existing output untouched.

claim_output is 1-3 for one command's outputs; claim_result adds simulate's
rule for the expensive result of a batch job: an existing result or
unfinished `.partial` is kept unless --overwrite (--resume continues the
`.partial`). The cheap derived files of the other commands are replaced.
The CLI declares each command's outputs as data (facepetsc.cli.OUTPUT_RULES).
"""
from __future__ import annotations

import errno
import os
import tempfile
from typing import Iterable

from .errors import InputError
from .results import OutputLock, partial_path


def same_file(a: str, b: str) -> bool:
    """True when the two paths name one file (or would: the same real path)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def writable_folder(folder: str) -> None:
    """InputError unless `folder` exists, is a folder and files can be created in
    it. Tries it: permission bits do not stop root, a read-only file system does.
    A missing folder is refused, never made."""
    folder = os.path.abspath(folder)
    if not os.path.exists(folder):
        raise InputError(f"cannot write in {folder}: no such folder (facepetsc does not create folders; "
                         "make it first)")
    if not os.path.isdir(folder):
        raise InputError(f"cannot write in {folder}: it is a file, not a folder")
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".facepetsc-write-test-")
    except OSError as exc:
        reason = "read-only file system" if exc.errno == errno.EROFS else (exc.strerror or str(exc))
        raise InputError(f"cannot write in {folder}: {reason}") from None
    os.close(fd)
    os.remove(tmp)


def check_output(path: str, inputs: Iterable[str] = (), suffixes: Iterable[str] | None = None,
                 also: Iterable[str] = (), what: str = "--out", folder_ok: bool = False) -> None:
    """InputError (one line) for an output path that cannot be written as asked
    (rules 1 and 2 of the module docstring); touches nothing.

    inputs: paths the command reads (the output must not be one of them);
    suffixes: the extensions allowed (lower case, with the dot);
    also: other files the command writes beside `path` (e.g. `.partial`, `.xdmf`),
    held to the same rules; folder_ok: `path` may be an existing folder (written
    into, or replaced by a written folder). `path` ending in a separator names a
    folder: it must exist."""
    path = os.fspath(path)
    if not path:
        raise InputError(f"{what}: empty path")
    if path.endswith(("/", os.sep)) and not folder_ok:
        raise InputError(f"{what} {path} names a folder; give a file name")
    if suffixes is not None:
        suffixes = tuple(suffixes)
        ext = os.path.splitext(path)[1].lower()
        if ext not in suffixes:
            raise InputError(f"{what} {path}: unsupported file type {ext or '(none)'!r}; "
                             f"use one of {', '.join(suffixes)}")
    targets = [path, *(os.fspath(a) for a in also)]
    for target in targets:
        if os.path.isdir(target) and not (folder_ok and target == path):
            raise InputError(f"{what} {target} is an existing folder; give a file name")
        for source in inputs:
            if source and os.path.exists(source) and same_file(target, source):
                raise InputError(f"{what} {target} is an input of this command; write the output elsewhere")
    folders = {path if (folder_ok and (os.path.isdir(path) or path.endswith(("/", os.sep)))) else
               os.path.dirname(os.path.abspath(path))}
    folders |= {os.path.dirname(os.path.abspath(t)) for t in targets[1:]}
    for folder in sorted(folders):
        writable_folder(folder)


def _stamp(path: str):
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size)


class OutputClaim:
    """An output held for the life of a write (claim_output): the lock on
    `<path>.lock`, and what its files were when the claim was taken, so that a
    failed job removes exactly the files it wrote itself (written / discard_written),
    never another job's nor an older file it did not replace. Use as a context
    manager or close() it."""

    def __init__(self, path: str, files: Iterable[str], lock: OutputLock | None):
        self.path = path
        self.files = list(dict.fromkeys(os.fspath(f) for f in files))
        self.lock = lock
        self._before = {f: _stamp(f) for f in self.files}

    def written(self) -> list[str]:
        """The claimed files created or replaced since the claim was taken."""
        return [f for f in self.files if _stamp(f) is not None and _stamp(f) != self._before[f]]

    def discard_written(self) -> list[str]:
        """Remove the files this holder wrote (a failed job's clean-up); returns them."""
        gone = []
        for f in self.written():
            try:
                os.remove(f)
                gone.append(f)
            except FileNotFoundError:
                pass
        return gone

    def close(self) -> None:
        if self.lock is not None:
            self.lock.close()
            self.lock = None

    def __enter__(self) -> OutputClaim:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def claim_output(path: str, inputs: Iterable[str] = (), also: Iterable[str] = (),
                 suffixes: Iterable[str] | None = None, what: str = "--out", folder_ok: bool = False,
                 lock: bool = True) -> OutputClaim:
    """Rules 1-3: check `path` and the files written beside it (`also`), then take
    the lock on `<path>.lock` (lock=False: the checks only, e.g. on the ranks of a
    collective job that do not write). Returns the held OutputClaim."""
    path = os.fspath(path)
    also = [os.fspath(a) for a in also]
    inputs = [os.fspath(i) for i in inputs if i]
    check_output(path, inputs=inputs, suffixes=suffixes, also=[*also, path + ".lock"], what=what,
                 folder_ok=folder_ok)
    return OutputClaim(path, [path, *also], OutputLock(path) if lock else None)


def claim_result(out: str, inputs: Iterable[str] = (), side: Iterable[str] = (), resume: bool = False,
                 overwrite: bool = False, resumable: bool = True) -> OutputClaim:
    """The batch result's claim (both simulate models; rank 0, before any work):
    claim_output on `out` with its `.partial` and the `side` files (XDMF ...),
    then the existing-result rule: an existing result or unfinished `.partial`
    is kept unless overwrite; resume (resumable models only) continues the
    `.partial`. Returns the held claim."""
    out = os.fspath(out)
    partial = partial_path(out)
    claim = claim_output(out, inputs, also=[partial, *side])
    claim.files.remove(out)  # the result appears by a rename of the .partial, never written in place
    try:
        if resume:
            if not os.path.exists(partial):
                raise InputError(f"--resume: no unfinished run at {partial}"
                                 + (f" ({out} is finished)" if os.path.exists(out) else ""))
        elif not overwrite:
            if os.path.exists(partial):
                how = "continue it with --resume, or start again with --overwrite" if resumable else \
                      "start again with --overwrite (it is replaced)"
                raise InputError(f"{partial} holds an unfinished run: {how}")
            if os.path.exists(out):
                raise InputError(f"{out} exists; --overwrite replaces it")
    except BaseException:
        claim.close()
        raise
    return claim
