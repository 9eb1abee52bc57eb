"""Errors raised for bad input: a map file, a config, a checkpoint, an argument.

Every entry point turns :class:`InputError` into one line on stderr and exit code 2.
The message names the problem and, where there is one, the fix.
"""

from __future__ import annotations

import re


class InputError(ValueError):
    """Bad user input (file, config, argument, message). One line, names problem and fix."""


def plain_int(text: str) -> int | None:
    """``text`` as an int if it is a plain decimal integer (an optional sign, then ASCII digits
    only), else None. ``int()`` takes more: ``'1_0'`` is 10 to it (Python's digit separator),
    ``' 7 '`` is 7 and ``'\u0663'`` (an Arabic-Indic three) is 3, so ``--robots 1_0`` ran a team
    of 10. A flag's number is what it reads as, or refused."""
    body = text[1:] if text[:1] in ("+", "-") else text
    if not (body.isascii() and body.isdigit()):
        return None
    return int(text)


def plain_int_error(text: str) -> str:
    """What :func:`plain_int` refused, and the fix (``'1_0'``: write 10)."""
    meant = plain_int(text.replace("_", "").strip())
    return (f"{text!r} is not a plain decimal integer; write digits 0-9 only (no '_' or spaces), "
            f"e.g. {meant if meant is not None else 5}")


_PLAIN_FLOAT = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|[+-]?(?:inf|infinity|nan)", re.I)


def plain_float(text: str) -> float | None:
    """``text`` as a float if it is a plain decimal number (``2.5``, ``-1e-3``, ``.5``; ``inf``
    and ``nan`` as words, for the checks after it to name), else None. ``float()`` takes
    ``'2_5'`` as 25, ``' 8 '`` as 8 and Arabic-Indic digits, as ``int()`` does (:func:`plain_int`)."""
    return float(text) if _PLAIN_FLOAT.fullmatch(text) else None


def plain_float_error(text: str) -> str:
    """What :func:`plain_float` refused, and the fix (``'2_5'``: write 25)."""
    meant = plain_float(text.replace("_", "").strip())
    return (f"{text!r} is not a plain decimal number; write digits 0-9 with an optional '.' and exponent "
            f"(no '_' or spaces), e.g. {meant if meant is not None else 2.5:g}")


def require(cond: bool, message: str) -> None:
    """Raise :class:`InputError` with ``message`` unless ``cond`` holds."""
    if not cond:
        raise InputError(message)


def name_refused(exc: OSError) -> str | None:
    """The one-line reason for an OSError the file system raises on a name itself (too long,
    a loop of links), naming the start of the path; None for any other OSError."""
    import errno

    if exc.errno not in (errno.ENAMETOOLONG, errno.ELOOP):
        return None
    name = str(exc.filename or "")
    shown = name if len(name) <= 60 else f"{name[:40]}...{name[-12:]} ({len(name)} characters)"
    fix = "check the symbolic links on it" if exc.errno == errno.ELOOP else "pass a shorter path"
    return f"the path '{shown}' is refused by the file system: {exc.strerror}; {fix}"


def disk_full(exc: BaseException, hint: str = "") -> str | None:
    """The one-line reason when ``exc`` is a write that found the disk full or the quota
    spent (itself, or what it was raised ``from``: not an error raised while handling one,
    which is an error of its own); None otherwise. ``hint``: what to add to 'run it again'."""
    import errno

    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
            where = f" writing '{e.filename}'" if e.filename else ""
            return (f"no space left on the device{where} ({e.strerror or 'disk full or quota spent'}); free some "
                    f"space and run it again{hint}")
        seen.add(id(e))
        e = e.__cause__
    return None


def check_readable(path, what: str) -> None:
    """Refuse a file that exists but cannot be opened (permissions, a device that fails) with
    that reason, before a loader would misreport it as malformed."""
    try:
        with open(path, "rb") as f:
            f.read(1)  # a file can open and still fail to read (EIO)
    except FileNotFoundError:
        return  # the loader's own "not found", which knows the fix
    except IsADirectoryError:
        raise InputError(f"{what} {str(path)!r} is a folder; pass a file") from None
    except OSError as exc:
        raise InputError(f"{what} {str(path)!r} cannot be read ({exc.strerror or type(exc).__name__}); "
                         "check its permissions, or pass another file") from None


def _nearest_existing(p):
    q = p
    while not q.exists() and q != q.parent:
        q = q.parent
    return q


def check_writable(path, flag: str, folder: bool = False, beside: bool = False):
    """Refuse at once, before any work, an output that cannot be written: a folder where a
    file goes (or a file where a folder goes), a path under a file, a place where nothing
    can be created, a symbolic link to nothing in no folder (the output goes where a link
    points), or a folder on the way, still to be made, with a name too long. It probes by creating and removing a scratch entry next to the output,
    so an existing output is left as it is (a pipe or device is not opened at all: opening
    and closing a FIFO would end its reader's stream). ``beside``: the output is written to a
    scratch file next to it and renamed over it, so its folder must take new files even
    when the output exists. Returns the path as a :class:`pathlib.Path`."""
    import os
    import tempfile
    from pathlib import Path

    p = Path(path)
    if str(path) == "":
        raise InputError(f"{flag}: empty path; pass a {'folder' if folder else 'file'} to write")
    if p.exists():
        if folder and not p.is_dir():
            raise InputError(f"{flag} {str(p)!r} is a file; pass a folder")
        if not folder and p.is_dir():
            raise InputError(f"{flag} {str(p)!r} is a folder; pass a file path")
    real = p
    if p.is_symlink() and not p.exists():  # a dangling link (or a loop): the output is made where it points
        try:
            os.stat(p)
        except OSError as exc:
            why = name_refused(exc)
            if why is not None:
                raise InputError(f"{flag}: {why}") from None
        real = Path(os.path.realpath(p))
        if folder or not real.parent.is_dir():  # nothing makes the folder a link points into
            raise InputError(f"{flag} {str(p)!r} is a symbolic link to {str(real)!r}, which does not exist"
                             f"{'' if folder else ' (nor its folder)'}; fix the link, or pass another path")
    where = p if folder and p.is_dir() else real.parent if real.parent.exists() else _nearest_existing(real.parent)
    if not where.is_dir():
        raise InputError(f"{flag} {str(p)!r}: {str(where)!r} is not a folder; pass a path in a folder")
    try:  # a missing folder on the way with a name too long: refused only when made, after the work
        longest = os.pathconf(where, "PC_NAME_MAX")
    except (OSError, ValueError):
        longest = 255
    q = where
    for part in real.parts[len(where.parts):]:
        q = q / part
        if len(os.fsencode(part)) > longest:
            import errno

            why = name_refused(OSError(errno.ENAMETOOLONG, os.strerror(errno.ENAMETOOLONG), str(p)))
            raise InputError(f"{flag}: {why}")
        if q.is_symlink() and not q.exists():  # a folder on the way that is a link to nothing: never made
            raise InputError(f"{flag} {str(p)!r}: {str(q)!r} is a symbolic link to {os.path.realpath(q)!r}, which "
                             "does not exist; fix the link, or pass another path")
    try:
        if not folder and p.exists():
            if p.is_file():
                with open(p, "ab"):  # appends nothing: an existing output is kept until it is written
                    pass
            if beside:
                os.rmdir(tempfile.mkdtemp(prefix=".swarm-probe-", dir=p.parent))
        else:
            os.rmdir(tempfile.mkdtemp(prefix=".swarm-probe-", dir=where))
    except OSError as exc:
        raise InputError(f"cannot write {flag} {str(p)!r} ({exc.strerror or exc}); pass a writable path") from None
    return p


def written(path, flag: str):
    """A context manager that turns an OSError while writing ``path`` into an InputError."""
    import contextlib

    @contextlib.contextmanager
    def guard():
        try:
            yield
        except OSError as exc:
            full = disk_full(exc)
            if full is not None:
                raise InputError(f"cannot write {flag} {str(path)!r}: {full}") from None
            raise InputError(f"cannot write {flag} {str(path)!r} ({exc.strerror or exc}); pass a writable path") from None

    return guard()


def write_atomically(path, flag: str, write) -> None:
    """:func:`replace_atomically`, a failure (a full disk) an InputError naming ``flag``."""
    with written(path, flag):
        replace_atomically(path, write)


def replace_atomically(path, write, mode: int | None = None) -> None:
    """Write ``path`` through ``write(file)`` (a binary file) into a temporary file beside it,
    synced, then moved into place: a failure leaves an old file whole and no part of a new
    one (OSError as it came).

    Through a symbolic link the file it points to is the one replaced (the link stays). What
    is no regular file (a pipe, a device, /dev/stdout however it resolves) and a file in a
    folder that takes no new files are written in place. So is a file with other hard links
    (a rename would leave them on the old content), its new content made whole in memory
    first, so that a failure to make it leaves the file as it was (a full disk while it is
    written in place is not undone: the price of keeping the link). The file gets ``mode``,
    else an existing file's mode, else what an ``open()`` would give it."""
    import contextlib
    import io
    import os
    import shutil
    import tempfile
    from pathlib import Path

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    real = Path(os.path.realpath(p))
    if is_special_path(p):
        with open(p, "wb") as f:  # never renamed over: /dev/stdout may resolve to a file
            write(f)
        return
    if real.is_file() and real.stat().st_nlink > 1:
        buf = io.BytesIO()
        write(buf)
        if mode is not None:  # before the content goes in: a private file is never readable with it
            os.chmod(real, mode)
        with open(real, "r+b") as f:
            f.write(buf.getbuffer())
            f.truncate()
            f.flush()
            os.fsync(f.fileno())
        return
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{real.name}.", suffix=".tmp", dir=real.parent)
    except PermissionError:
        if not (real.is_file() and os.access(real, os.W_OK)):
            raise
        with open(real, "wb") as f:  # a writable file in a folder that takes no new ones
            write(f)
        return
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        if mode is not None:
            os.chmod(tmp, mode)
        elif real.is_file():
            shutil.copymode(real, tmp)
        else:
            mask = os.umask(0)
            os.umask(mask)
            os.chmod(tmp, 0o666 & ~mask)  # as an open() would have made it, not mkstemp's 0600
        os.replace(tmp, real)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def is_special_path(p) -> bool:
    """Whether ``p`` is written in place, never through a file beside it (see
    :func:`replace_atomically`): it, or a link on its way, is under /dev, /proc or /sys, or it
    exists and is no regular file (a pipe, a device)."""
    import os
    from pathlib import Path

    if any(str(hop).startswith(("/dev/", "/proc/", "/sys/")) for hop in _link_hops(p)):
        return True
    real = Path(os.path.realpath(p))
    return real.exists() and not real.is_file()


def _link_hops(p) -> list:
    """``p`` made absolute and every path its chain of symbolic links passes through (at most
    40 hops): /dev/stdout -> /proc/self/fd/1 -> the file stdout is redirected to."""
    import os
    from pathlib import Path

    hops = [Path(os.path.abspath(p))]
    while len(hops) < 40 and hops[-1].is_symlink():
        target = Path(os.readlink(hops[-1]))
        hops.append(target if target.is_absolute() else Path(os.path.abspath(hops[-1].parent / target)))
    return hops


def distinct_paths(outputs: dict, inputs: dict | None = None) -> None:
    """InputError when two of ``outputs`` (flag -> path or None) name one file, or one names a
    file of ``inputs`` (flag -> path): the later write would replace the other, or the input."""
    import os
    from pathlib import Path

    seen: dict = {}
    for flag, path in list((inputs or {}).items()) + list(outputs.items()):
        if path is None or str(path) == "":
            continue
        p = Path(path).expanduser().resolve()
        keys = [p]
        try:  # a hard link is another name of the same file: an output through it writes the input
            st = os.stat(p)
            keys.append(("inode", st.st_dev, st.st_ino))
        except OSError:
            pass
        hit = next((k for k in keys if k in seen), None)
        if hit is not None and (flag in outputs):
            other = seen[hit]
            what = "an input" if other in (inputs or {}) else "another output"
            if hit != p:
                what += ", the same file under another name"
            raise InputError(f"{flag} {str(path)!r} is also {other} ({what}): one would overwrite the other; "
                             "pass a different path")
        for k in keys:
            seen.setdefault(k, flag)



def map_inputs(spec: str) -> dict:
    """The files map ``spec`` reads, as :func:`distinct_paths` takes its inputs."""
    from worldsim.maps import map_files

    return dict(zip(("--map", "--map's image"), map_files(spec), strict=False))
