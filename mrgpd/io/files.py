"""Where every file is opened for reading and written: regular files only, size-bounded, no
FIFO or device; outputs replaced atomically, never through a symbolic link (the hostile-input
issue's one reader and one writer). Every other module of mrgpd.io reads and writes through here."""
from __future__ import annotations

import errno
import json
import os
import stat
import sys
import uuid
from io import BytesIO
from pathlib import Path

import numpy as np

from ..config import RuntimeConfig
from ..errors import InputError


# Size limits of the files we read (a camera.json that is /dev/zero, a 10 GB "PNG"): a file over
# its limit is refused before it is read, and reads stop at the limit whatever stat() said.
MAX_JSON_BYTES = 64 * 1024 * 1024
MAX_CLOUD_BYTES = 2 * 1024 ** 3
MAX_MESH_BYTES = 256 * 1024 ** 2  # an object's or the hand's mesh, read by name by trimesh or PyBullet


def _default_max_pixels() -> int:
    return RuntimeConfig.max_image_pixels


def _not_readable(path, what: str, e: OSError) -> InputError:
    """The one-line InputError of an OSError met opening or reading `path`."""
    if isinstance(e, FileNotFoundError):
        return InputError(f"{path}: file not found" + ("" if what == "file" else f" ({what})"))
    if e.errno == errno.ELOOP:
        return InputError(f"{path}: symbolic link loop (the link points back at itself)")
    if e.errno == errno.ENAMETOOLONG:
        return InputError(f"{path}: file name too long")
    if e.errno == errno.ENXIO:  # open() of a socket, or of a FIFO's write end
        return InputError(f"{path}: not a regular file (a socket or pipe), expected a {what}")
    return InputError(f"{path}: cannot read {what} ({e.strerror})")


def _check_mode(st: os.stat_result, path, what: str) -> None:
    if stat.S_ISDIR(st.st_mode):
        raise InputError(f"{path}: is a folder, expected a {what}")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{path}: not a regular file (a device or pipe), expected a {what}")


def check_file(path: Path, what: str = "file", limit: int | None = None) -> os.stat_result:
    """stat() a file we are about to read, or hand to a library that reads it by name (PyBullet,
    trimesh): missing, a symlink loop, a folder, a device (e.g. /dev/zero) or FIFO, or (with
    `limit`) over `limit` bytes are one-line InputErrors naming the path."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise _not_readable(path, what, e) from None
    _check_mode(st, path, what)
    if limit is not None and st.st_size > limit:
        raise InputError(f"{path}: {what} is {st.st_size} bytes, over the {limit}-byte limit")
    return st


def confined_path(path: str | Path, roots, what: str = "file") -> Path:
    """`path` with every symbolic link resolved, refused (one-line InputError) unless it lies
    inside one of the folders `roots` (each resolved too): a link out of them counts as outside."""
    path = Path(path)
    real = Path(os.path.realpath(path))
    for root in [roots] if isinstance(roots, (str, Path)) else roots:
        if real.is_relative_to(os.path.realpath(root)):
            return real
    names = " or ".join(str(r) for r in ([roots] if isinstance(roots, (str, Path)) else roots))
    raise InputError(f"{path}: {what} lies outside {names}")


def read_bytes_limited(path: str | Path, limit: int, what: str = "file", within=None) -> bytes:
    """The bytes of a regular file of at most `limit` bytes: the one place files are opened for
    reading. Refused with a one-line InputError naming the path: missing, a folder, a FIFO,
    device or socket, over `limit` bytes, or (with `within`, a folder or a list of folders) a
    path outside `within`, symbolic links resolved."""
    path = Path(path)
    target = confined_path(path, within, what) if within is not None else path
    check_file(target, what)  # a device is refused before open(), which can act on one (a tape rewinds)
    # O_NONBLOCK: a FIFO swapped in after the stat() opens at once instead of waiting for a writer.
    # O_NOFOLLOW on a confined path, already resolved: a link swapped in since cannot lead out.
    flags = os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | (os.O_NOFOLLOW if within is not None else 0)
    try:
        fd = os.open(target, flags)
    except OSError as e:
        raise _not_readable(path, what, e) from None
    try:
        st = os.fstat(fd)  # what was opened, not what the path named a moment ago
        _check_mode(st, path, what)
        if st.st_size > limit:
            raise InputError(f"{path}: {what} is {st.st_size} bytes, over the {limit}-byte limit")
        chunks, size = [], 0
        while size <= limit:  # read at most limit + 1 bytes, whatever fstat() said
            chunk = os.read(fd, min(limit + 1 - size, 1 << 24))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as e:
        raise _not_readable(path, what, e) from None
    finally:
        os.close(fd)
    if size > limit:  # grew while we read it
        raise InputError(f"{path}: {what} is over the {limit}-byte limit")
    return b"".join(chunks)


def read_json(path: Path, limit: int = MAX_JSON_BYTES):
    """A JSON file's content, read size-bounded; InputError naming the file when it is not JSON."""
    data = read_bytes_limited(path, limit, "JSON file")
    try:
        return json.loads(data)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not valid JSON (not UTF-8 text)") from None
    except RecursionError:
        raise InputError(f"{path}: JSON nested too deeply") from None
    except ValueError:  # Python's limit on int('123...'), which guards against quadratic parsing
        raise InputError(f"{path}: not valid JSON (an integer of more than {sys.get_int_max_str_digits()} "
                         "digits)") from None


def check_replaceable(path: str | Path, what: str = "output", label: str | None = None) -> os.stat_result | None:
    """lstat() an output about to be written: None when nothing is there, its stat when it is a
    regular file; a one-line InputError when it is a symbolic link (writing would replace the
    link, and through it the user meant the target), a folder, a device, FIFO or socket (as root,
    `--json /dev/stdout` would replace the device node), or the name is too long. `label` starts
    the errors of those kinds (default: the path; a CLI check gives its flag too)."""
    path = Path(path)
    name = label or str(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    except OSError as e:
        if e.errno == errno.ENAMETOOLONG:
            raise InputError(f"{path}: {what} name too long (at most 255 bytes a name)") from None
        if e.errno == errno.ENOTDIR:
            raise InputError(f"{path}: cannot write the {what}: a parent of it is a file, not a folder") from None
        raise InputError(f"{path}: cannot write the {what} ({e.strerror})") from None
    if stat.S_ISLNK(st.st_mode):
        raise InputError(f"{name}: is a symbolic link; refusing to replace it (give the path it points to)")
    if stat.S_ISDIR(st.st_mode):
        raise InputError(f"{name}: is a folder; give a file path")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{name}: exists and is not a regular file (a device, FIFO or socket); refusing to "
                         "replace it")
    return st


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file and a rename: readers never see half a
    file, and a crash leaves the old one. Only a regular file (or nothing) is replaced: a
    symbolic link, device or FIFO there is a one-line InputError (`check_replaceable`)."""
    path = Path(path)
    check_replaceable(path)
    # The temporary name is bounded: a long output name must not make it over the 255-byte limit.
    tmp = path.parent / f".{path.name[:64]}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        # O_EXCL|O_NOFOLLOW: never through a link or onto a file someone else put there; the
        # umask applies, unlike mkstemp's 0600.
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666)
    except OSError as e:
        raise InputError(f"{path}: cannot write ({e.strerror})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())  # the data is on disk before the rename makes it the file
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> Path:
    """`atomic_write_bytes` of UTF-8 text, making missing parent folders; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, text.encode())
    return path


def npz_bytes(compressed: bool = False, **arrays) -> bytes:
    """The bytes of an .npz of plain arrays (no pickles), for `atomic_write_bytes`."""
    buf = BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return buf.getvalue()


def append_text(path: str | Path, text: str) -> None:
    """Append `text` to a log file, made when missing: never through a symbolic link
    (O_NOFOLLOW) and only onto a regular file, so a link or FIFO put at a log's place is a
    one-line InputError, not a write into whatever it names."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC,
                     0o666)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise InputError(f"{path}: is a symbolic link; refusing to write the log through it") from None
        raise InputError(f"{path}: cannot write the log ({e.strerror})") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise InputError(f"{path}: not a regular file (a device or pipe); refusing to write the log into it")
        os.write(fd, text.encode())
    finally:
        os.close(fd)
