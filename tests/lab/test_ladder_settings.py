"""The ladder's --set: a dotted path read as the field's own type."""

import pytest

from services.lab.experiments.ladder import with_setting
from services.learner.settings import ExperimentSettings


def test_numbers_bools_and_tuples_are_read_as_the_fields_types():
    s = ExperimentSettings()
    s = with_setting(s, ["world", "lane_change_every_s"], "3,8")
    assert s.world.lane_change_every_s == (3.0, 8.0)
    s = with_setting(s, ["learner", "steer_weight"], "7")
    assert s.learner.steer_weight == 7.0
    assert with_setting(s, ["world", "lane_change_timeout_s"], "5.5").world.lane_change_timeout_s == 5.5


def test_a_wrong_path_or_a_tuple_of_the_wrong_length_is_a_clear_error():
    with pytest.raises(ValueError, match="takes 2 comma-separated values"):
        with_setting(ExperimentSettings(), ["world", "lane_change_every_s"], "3")
    with pytest.raises(ValueError, match="no setting 'nope'"):
        with_setting(ExperimentSettings(), ["world", "nope"], "1")
