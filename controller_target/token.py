"""The admin session token: a random secret in a file only the session's user can read.

The controller creates it at start (``secrets.token_urlsafe``, 192 bits) and writes it with
mode 0600 to ``--admin-token-file`` or, by default, ``<runtime dir>/admin-<port>.token``,
where the runtime dir is ``$XDG_RUNTIME_DIR/hil-workbench`` or ``/tmp/hil-workbench-<uid>``
(mode 0700, refused if another user owns it or others can write it). ``HIL_ADMIN_TOKEN``
in the environment sets the token instead (containers). The file is removed at exit.
Clients (``hil tune`` and friends) read the same path for the port they talk to.
"""

from __future__ import annotations

import os
import secrets
import stat
import tempfile
from pathlib import Path

ENV_TOKEN = "HIL_ADMIN_TOKEN"


class TokenError(OSError):
    pass


def runtime_dir() -> Path:
    base = os.environ.get("XDG_RUNTIME_DIR")
    if base and os.path.isdir(base):
        return Path(base) / "hil-workbench"
    return Path("/tmp") / f"hil-workbench-{os.getuid()}"


def default_token_path(port: int) -> Path:
    return runtime_dir() / f"admin-{int(port)}.token"


def _private_dir(d: Path) -> None:
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = d.lstat()
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
        raise TokenError(f"token directory {d} is not a private directory of this user "
                         f"(owner uid {st.st_uid}, mode {stat.S_IMODE(st.st_mode):o}); remove it "
                         "or set XDG_RUNTIME_DIR")


def new_token() -> str:
    return os.environ.get(ENV_TOKEN) or secrets.token_urlsafe(24)


def write_token(path: Path, token: str) -> Path:
    """Write ``token`` to ``path`` with mode 0600 (replacing a stale file of ours)."""
    path = Path(path)
    _private_dir(path.parent) if path.parent == runtime_dir() else path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)  # 0600
    try:
        os.write(fd, token.encode() + b"\n")
    finally:
        os.close(fd)
    os.replace(tmp, path)
    return path


def read_token(path: Path) -> str:
    path = Path(path)
    try:
        st = path.stat()
        text = path.read_text().strip()
    except FileNotFoundError:
        raise TokenError(f"no token file at {path}: is the controller running on that port, as "
                         "this user? (give --token-file for another session)") from None
    except OSError as exc:
        raise TokenError(f"cannot read the token file {path}: {exc.strerror}") from None
    if st.st_mode & 0o077:
        raise TokenError(f"token file {path} is readable by others (mode "
                         f"{stat.S_IMODE(st.st_mode):o}); expected 0600: chmod 600 it")
    return text


def remove_token(path: Path, token: str) -> None:
    """Remove ``path`` if it still holds our token (a newer session may have replaced it)."""
    try:
        if Path(path).read_text().strip() == token:
            os.unlink(path)
    except OSError:
        pass
