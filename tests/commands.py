"""What the command-line tests share: the smallest budget that runs train.py's whole path, and the one line
of a refused command line."""
import pytest

from machinery import flags

# the smallest budget that runs the whole path; lr and cue strength given, as the resume tests change them
TINY = ["--steps", "2", "--n-demos", "2", "--eval-episodes", "2", "--methods", "baseline", "--seeds", "0",
        "--workers", "1", "--lr", "0.001", "--cue-strength", "1.0", "--no-pretrain"]


def usage_error(argv, capsys, parse=flags.parse_args) -> str:
    """The one line of a refused command line (after argparse's usage), checking that it exits with 2."""
    with pytest.raises(SystemExit) as e:
        parse(argv)
    assert e.value.code == 2
    return capsys.readouterr().err.strip().splitlines()[-1]
