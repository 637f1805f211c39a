"""`hil config`: dump/check, and the key table in docs/configuration.md stays current."""

import subprocess
import sys

import hil_config.schema as C
from hil.cli import main
from hil.commands.config import key_table
from hil_tests.programs import REPO


def test_docs_embed_the_current_key_table():
    doc = (REPO / "docs" / "configuration.md").read_text()
    block = doc.split("<!-- keys:begin -->\n", 1)[1].split("<!-- keys:end -->", 1)[0]
    assert block == key_table(), "run: hil config --markdown, and paste it into docs/configuration.md"


def test_dump_round_trips_and_check_reports(tmp_path, capsys):
    assert main(["config", "--dump"]) == 0
    text = capsys.readouterr().out
    assert C.loads(text) == C.Config()
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\nkp = [1, 2, 'x']\n")
    r = subprocess.run([sys.executable, "-m", "hil", "config", "--check", "--config", str(bad)],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "controller.kp = [1, 2, 'x']: expected a number or a list of numbers" in r.stderr


def test_check_takes_the_file_as_its_own_argument(tmp_path, capsys):
    good = tmp_path / "good.toml"
    good.write_text("[link]\nmode = 'realtime'\n")
    assert main(["config", "--check", str(good)]) == 0
    assert main(["config", "--check", "--config", str(good)]) == 0
    assert main(["config", "--check"]) == 0
    assert capsys.readouterr().out.splitlines() == [f"{good}: ok", f"{good}: ok", "defaults: ok"]
    assert main(["config", "--check", str(good), "--config", str(tmp_path / "other.toml")]) == 2
    assert "give the file to check once" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[link]\nmode = 'fast'\n")
    assert main(["config", "--check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "link.mode = 'fast': expected one of" in err and err.count("\n") == 1
