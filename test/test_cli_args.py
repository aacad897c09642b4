"""One name per concept across the front-ends: ``--trials`` (``--seeds`` its deprecated alias)."""

import pytest

from boxpush_ros.cli import experiment, explore, report, train

PARSERS = {"train": train.build_parser, "experiment": experiment.build_parser,
           "explore": explore.build_parser, "report": report.build_parser}
REQUIRED = {"explore": ["--out", "x"]}


@pytest.mark.parametrize("name", sorted(PARSERS))
@pytest.mark.parametrize("flag", ["--trials", "--seeds"])
def test_trials_and_its_deprecated_alias(name, flag):
    args = PARSERS[name]().parse_args([flag, "7", *REQUIRED.get(name, [])])
    assert args.trials == 7
    assert not hasattr(args, "seeds")


@pytest.mark.parametrize("name", sorted(PARSERS))
def test_help_names_trials_and_marks_seeds_deprecated(name):
    text = PARSERS[name]().format_help()
    assert "--trials N" in text and "deprecated alias of --trials" in text
