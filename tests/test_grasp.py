"""The measured capture region of a grasp (``sim.grasp``): real contacts in the simulator."""

import pytest

from vlm2vla_lab.sim.grasp import capture_radius_cm, grasp_capture, grasp_once


def test_carrot_lifts_within_3_cm_in_every_direction_and_not_at_4():
    table = grasp_capture("carrot", radii_cm=(0.0, 3.0, 4.0), directions=8, seeds=(0,))
    assert len(table) == 1 + 8 + 8
    assert table[table.radius_cm <= 3.0].lifted.eq(1.0).all()
    four = table[table.radius_cm == 4.0]
    assert four.lifted.lt(1.0).any()  # sideways (along y) the fingers miss it
    assert capture_radius_cm(table) == 3.0


def test_capture_is_wider_along_the_carrot_than_across_it():
    # a capsule 7 cm long along x: 4.5 cm off along x still lifts it, 4.5 cm along y does not
    assert grasp_once("carrot", 4.5, 0.0, seed=0)
    assert not grasp_once("carrot", 0.0, 4.5, seed=0)


def test_capture_radius_stops_at_the_first_failing_radius():
    import pandas as pd

    table = pd.DataFrame({"radius_cm": [0.0, 1.0, 1.0, 2.0, 3.0], "lifted": [1.0, 1.0, 0.5, 1.0, 1.0]})
    assert capture_radius_cm(table) == 0.0


def test_unknown_object_says_so():
    with pytest.raises(ValueError, match="no task is known"):
        grasp_once("teapot")
    with pytest.raises(ValueError, match="has no 'eggplant'"):
        grasp_once("eggplant", task="pick_up_carrot")
