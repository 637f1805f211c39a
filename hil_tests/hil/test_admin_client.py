"""The admin client of the hil verbs (tune, estop, dash): which token it sends where."""

import pytest

from controller_target import token as tk
from hil.admin_client import find_token
from hil.errors import UserError


def test_the_local_token_is_never_sent_to_another_host(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    monkeypatch.delenv(tk.ENV_TOKEN, raising=False)
    tk.write_token(tk.default_token_path(50002), "z" * 32)
    assert find_token(("127.0.0.1", 50002)) == "z" * 32
    assert find_token(("localhost", 50002)) == "z" * 32
    with pytest.raises(UserError, match="on another host: give its session's token"):
        find_token(("192.0.2.7", 50002))
