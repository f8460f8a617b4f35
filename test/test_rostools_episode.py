"""The demo's node parameters (rostools.episode.node_parameters): what each mode sets up."""

import pytest

from cert_mppi_ros.rostools.episode import DemoConfig, node_parameters


def test_lockstep_watches_the_rollout_model_and_real_time_leaves_the_prediction_test_off():
    lockstep = node_parameters(DemoConfig(mode="lockstep"))["certificate_monitor"]
    assert lockstep.get("watch_prediction", True) is not False and "rollout_model" in lockstep
    # real time: a command acts from the plant tick after it arrives, runs last minutes; the calibration is
    # of the call-grid loop over 12 s episodes
    realtime = node_parameters(DemoConfig(mode="realtime"))["certificate_monitor"]
    assert realtime["watch_prediction"] is False
    asked = node_parameters(
        DemoConfig(mode="realtime", overrides={"certificate_monitor": {"watch_prediction": True}})
    )["certificate_monitor"]
    assert asked["watch_prediction"] is True and "rollout_model" in asked


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_another_predictor_has_no_calibration_and_the_test_is_off(mode):
    params = node_parameters(DemoConfig(mode=mode, overrides={"controller": {"model": "plant"}}))
    assert params["certificate_monitor"]["watch_prediction"] is False
