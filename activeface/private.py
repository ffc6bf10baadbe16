"""Files only their owner may read: folders made 0700 and files 0600 whatever the umask, secrets
that others may write refused, key files read in one line.

The data dir holds biometric data (the gallery's embeddings and names) and credentials (the
keys file's hashes and token secret, the local admin key): another local user must neither read
them nor plant a key. A umask only clears bits of the mode asked for, so a file opened with 0600
or a folder made with 0700 is at most that, under a umask of 022 or of 000 alike; each is also
chmod-ed to exactly that, in case a umask cleared owner bits. Folders are made one level at a
time: ``Path.mkdir(parents=True)`` makes the missing parents with 0777 less the umask.
"""

from __future__ import annotations

import logging
import os
import stat
from pathlib import Path

from activeface.errors import ActivefaceError

log = logging.getLogger(__name__)

PRIVATE_DIR_MODE = 0o700
PRIVATE_FILE_MODE = 0o600

#: Mode bits that let someone other than the owner change a file.
_OTHERS_WRITE = stat.S_IWGRP | stat.S_IWOTH
_OTHERS_READ = stat.S_IRGRP | stat.S_IROTH


class UnsafeFileError(ActivefaceError):
    """A secret that someone other than its owner may write, or a key file that cannot be read."""


def private_dir(path: Path) -> Path:
    """``path`` as a folder, each folder created here mode 0700 (an existing one is left as
    it is: its owner chose its mode)."""
    missing: list[Path] = []
    current = path
    while not current.exists():
        missing.append(current)
        if current.parent == current:
            break
        current = current.parent
    for folder in reversed(missing):
        try:
            folder.mkdir(mode=PRIVATE_DIR_MODE)
        except FileExistsError:
            continue  # made meanwhile by another process: its mode is its maker's
        os.chmod(folder, PRIVATE_DIR_MODE)  # the umask may have cleared owner bits
    return path


def create_private_file(path: Path) -> int:
    """A new file at ``path`` (never an existing one, never through a symlink), mode 0600; its
    descriptor, open for writing. FileExistsError when there is one."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, PRIVATE_FILE_MODE)
    os.fchmod(fd, PRIVATE_FILE_MODE)
    return fd


def make_private(path: Path) -> None:
    """Take group and others' access away from ``path`` if it exists and this user owns it (a
    gallery written by an earlier version, 0644); logged, since the owner may wonder."""
    try:
        found = path.stat()
    except FileNotFoundError:
        return
    mode = stat.S_IMODE(found.st_mode)
    if mode & (_OTHERS_READ | _OTHERS_WRITE) == 0 or found.st_uid != os.geteuid():
        return
    os.chmod(path, mode & ~(_OTHERS_READ | _OTHERS_WRITE | stat.S_IXGRP | stat.S_IXOTH))
    log.warning("%s was mode %04o: took group and others' access away", path, mode)


def refuse_writable_by_others(path: Path, what: str) -> None:
    """UnsafeFileError when group or others may write ``path`` (as ssh refuses such keys): a
    local user could plant a key there. Others reading it is logged: they may learn a key."""
    try:
        mode = stat.S_IMODE(path.stat().st_mode)
    except FileNotFoundError:
        return
    if mode & _OTHERS_WRITE:
        raise UnsafeFileError(
            f"{what} {path} is writable by group or others (mode {mode:04o}): any local user "
            f"could plant a key; chmod 600 {path}"
        )
    if mode & _OTHERS_READ:
        log.warning("%s %s is readable by group or others (mode %04o): chmod 600 %s",
                    what, path, mode, path)  # fmt: skip


#: A key file is one line; more is not a key file (and a device is never read to its end).
MAX_KEY_FILE_BYTES = 4096


def read_key_file(path: Path, what: str = "the API key file") -> str:
    """The key in ``path`` (its text, stripped); UnsafeFileError, one line, when it is missing,
    not a regular file, unreadable, too long or empty: a key file named is never ignored."""

    def refused(reason: str) -> UnsafeFileError:
        return UnsafeFileError(f"cannot read {what} {path}: {reason}")

    try:
        if not stat.S_ISREG(path.stat().st_mode):
            raise refused("not a regular file")
        with path.open("rb") as handle:
            data = handle.read(MAX_KEY_FILE_BYTES + 1)
    except FileNotFoundError:
        raise refused("no such file") from None
    except OSError as error:
        raise refused(error.strerror or type(error).__name__) from None
    if len(data) > MAX_KEY_FILE_BYTES:
        raise refused(f"longer than {MAX_KEY_FILE_BYTES} bytes: not a key file")
    try:
        key = data.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise refused("not UTF-8 text") from None
    if not key:
        raise refused("it is empty")
    return key
