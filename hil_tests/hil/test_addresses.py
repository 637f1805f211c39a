"""One loopback rule for every client and server of the hil CLI (hil/addresses.py)."""

import pytest

from hil.addresses import is_loopback


@pytest.mark.parametrize("host", ["localhost", "LOCALHOST", "localhost.", "127.0.0.1",
                                  "127.1.2.3", "::1", "[::1]", " 127.0.0.1 "])
def test_loopback_hosts(host):
    assert is_loopback(host)


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.168.1.2", "example.com",
                                  "127.0.0.1.attacker.example", "localhost.example", "",
                                  "[::1", "128.0.0.1"])
def test_other_hosts_are_not(host):
    assert not is_loopback(host)
