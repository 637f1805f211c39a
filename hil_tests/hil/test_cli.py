"""``hil.cli.main``: a Ctrl-C ends in one line and exit 130, whenever it comes."""

import pytest

from hil import cli


def _interrupt(*_args, **_kwargs):
    raise KeyboardInterrupt


@pytest.mark.parametrize("argv, line", [(["up"], "hil up: interrupted\n"),
                                        (["--help"], "hil: interrupted\n")])
def test_a_ctrl_c_while_the_commands_load_is_one_line(monkeypatch, capsys, argv, line):
    # the first half second of `hil ...` imports the subcommand's modules (Pinocchio,
    # numpy): a Ctrl-C then printed an import's traceback
    monkeypatch.setattr(cli, "build_parser", _interrupt)
    assert cli.main(argv) == 130
    assert capsys.readouterr().err == line


def test_a_ctrl_c_while_a_command_runs_is_one_line(monkeypatch, capsys):
    args = cli.build_parser("config").parse_args(["config", "--dump"])
    monkeypatch.setattr(cli, "build_parser", lambda _c: _Parser(args, _interrupt))
    assert cli.main(["config", "--dump"]) == 130
    assert capsys.readouterr().err == "hil config: interrupted\n"


class _Parser:
    """The real parse of the arguments, with the command's function replaced."""

    def __init__(self, args, func):
        self.args = args
        args.func = func

    def parse_args(self, _argv):
        return self.args
