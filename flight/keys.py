"""Shared secret keys of the flight stack: the MAVLink 2 signing key (flight process <-> autopilot) and the
cloud stream's MAC key (sensor bridge -> flight process). Both are 32 random bytes, written as 64 hex
characters: inline in a config file (`mavlink_key:`, `cloud_key:` in deploy/companion.yaml) or alone in a
key file (`--mavlink-key-file`, `--cloud-key-file`; what `dualtrack fly` writes for each flight).

A key is a secret: a file that holds one must not be readable by the group or by others, and must be owned
by the process's effective user or by root (as ssh insists of a private key), and no key is ever written
to a log, a message or an error (`describe` gives a fingerprint that identifies a key without revealing it).

    python -c "import secrets; print(secrets.token_hex(32))"   # a new key
"""

from __future__ import annotations

import hashlib
import os
import secrets
import stat
from pathlib import Path

KEY_BYTES = 32
MAX_KEY_FILE_BYTES = 4096  # a key file is 64 characters and a newline; anything much longer is not one


class KeyFileError(ValueError):
    """A key that cannot be used (bad input: exit status 2). The message never contains the key."""


def parse_key(text: str, where: str) -> bytes:
    """32 bytes from 64 hex characters (surrounding whitespace ignored)."""
    if not isinstance(text, str):
        raise KeyFileError(f"{where}: a key is 64 hex characters (32 bytes), got a {type(text).__name__}")
    text = text.strip()
    if len(text) != 2 * KEY_BYTES:
        raise KeyFileError(f"{where}: a key is 64 hex characters (32 bytes), got {len(text)} characters")
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise KeyFileError(f"{where}: a key is 64 hex characters (32 bytes); this one is not hex") from None
    if key == bytes(KEY_BYTES):
        raise KeyFileError(f"{where}: the all-zero key is not a key (MAVLink reads it as 'signing off')")
    return key


def check_private(path: Path, what: str) -> None:
    """Refuse a file that holds a secret and that the group or others can read, that another user than the
    effective one (or root) owns, or that is not a file."""
    try:
        st = os.stat(path)
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read the {what}: {exc.strerror}") from None
    _check_secret_file(st, path, what)


def _check_secret_file(st: os.stat_result, path: Path, what: str) -> None:
    """A regular file, readable by its owner only, owned by this user or root (check_private's rules)."""
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"{path}: the {what} is not a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(
            f"{path}: the {what} holds a key and is readable by others (mode {stat.S_IMODE(st.st_mode):03o}); "
            f"chmod 600 {path}"
        )
    _check_owner(st, path, what)


def _check_owner(st: os.stat_result, path: Path, what: str) -> None:
    """Refuse a file that holds a secret and belongs to someone other than this process's effective user
    or root (as ssh does): its owner can change it, or make it readable, at any time."""
    euid = os.geteuid()
    if st.st_uid not in (euid, 0):
        raise KeyFileError(
            f"{path}: the {what} holds a key and is owned by uid {st.st_uid}, not by this user (uid {euid}) or "
            f"root; chown it to uid {euid}"
        )


def check_not_writable(path: Path, what: str) -> None:
    """Refuse a file that the group or others can write (a config file: it names the keys, the endpoints
    and the mission). A file that cannot be stat'ed is left to its reader to report."""
    try:
        st = os.stat(path)
    except (OSError, ValueError):
        return
    if stat.S_ISREG(st.st_mode) and st.st_mode & 0o022:
        raise KeyFileError(
            f"{path}: the {what} is writable by the group or others (mode {stat.S_IMODE(st.st_mode):03o}) and "
            f"names the keys, the endpoints and the mission; chmod go-w {path}"
        )


def load_key_file(path: str | Path) -> bytes:
    """The key in a key file (64 hex characters); refuses a file the group or others can read, one owned by
    another user than the effective one (root's are believed), and anything
    that is not a regular file (opened without blocking, checked on the open file: no FIFO waits, no
    device is read, and nothing can be swapped in between the check and the read)."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read the key file: {exc.strerror}") from None
    try:
        _check_secret_file(os.fstat(fd), path, "key file")
        raw = os.read(fd, MAX_KEY_FILE_BYTES + 1)
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read the key file: {exc.strerror}") from None
    finally:
        os.close(fd)
    if len(raw) > MAX_KEY_FILE_BYTES:
        raise KeyFileError(f"{path}: not a key file (more than {MAX_KEY_FILE_BYTES} bytes)")
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise KeyFileError(f"{path}: a key file holds 64 hex characters; this one is not text") from None
    return parse_key(text, str(path))


def new_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def write_key_file(path: str | Path, key: bytes) -> Path:
    """Write `key` as hex to a new file only its owner can read (mode 600)."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return path


def redacted(config) -> dict:
    """A dataclass as a dict for a log (dataclasses.asdict), every key in it (a field named *_key) replaced by
    its fingerprint (`describe`), never the key: the flight process's settings, the SITL's configuration."""
    import dataclasses

    out = dataclasses.asdict(config)
    for name in out:
        if name.endswith("_key"):
            out[name] = describe(out[name])
    return out


def describe(key: bytes | None) -> str:
    """A key's fingerprint for logs and messages (the first 8 hex characters of its SHA-256), never the key."""
    if key is None:
        return "none"
    return "sha256:" + hashlib.sha256(key).hexdigest()[:8]
