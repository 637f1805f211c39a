"""The admin session token file: private, found by port, removed only if still ours."""

import os
import stat

import pytest

from controller_target import token as tk


def test_written_0600_in_a_private_dir_and_read_back(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    monkeypatch.delenv(tk.ENV_TOKEN, raising=False)
    secret = tk.new_token()
    assert len(secret) >= 32 and secret != tk.new_token()
    path = tk.write_token(tk.default_token_path(50002), secret)
    assert path == tmp_path / "hil-workbench" / "admin-50002.token"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert tk.read_token(path) == secret
    tk.remove_token(path, "someone else's")
    assert path.exists()
    tk.remove_token(path, secret)
    assert not path.exists()


def test_a_readable_token_file_or_a_shared_dir_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    path = tk.write_token(tk.default_token_path(1), "x" * 32)
    os.chmod(path, 0o644)
    with pytest.raises(tk.TokenError, match="readable by others.*chmod 600"):
        tk.read_token(path)
    os.chmod(path.parent, 0o777)
    with pytest.raises(tk.TokenError, match="not a private directory"):
        tk.write_token(tk.default_token_path(2), "y" * 32)
    with pytest.raises(tk.TokenError, match="no token file"):
        tk.read_token(tmp_path / "nope.token")
