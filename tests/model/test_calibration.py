"""Split conformal radii: the finite-sample-corrected quantile by hand, and coverage on exchangeable data."""

from __future__ import annotations

import numpy as np
import pytest

from model.calibration import calibrate, conformal_quantile, coverage_and_width, make_scale


def test_the_conformal_quantile_by_hand():
    scores = np.array([5.0, 1.0, 4.0, 2.0, 3.0, 9.0, 7.0, 8.0, 6.0])  # n = 9
    assert conformal_quantile(scores, 0.5) == 5.0  # ceil(10 * 0.5) = 5th smallest
    assert conformal_quantile(scores, 0.8) == 8.0  # ceil(10 * 0.8) = 8th, not the plain 80% quantile (7.4)
    assert conformal_quantile(scores, 0.9) == 9.0  # ceil(10 * 0.9) = 9th = the largest
    assert conformal_quantile(scores, 0.95) == np.inf  # ceil(9.5) = 10 > n: no finite radius is guaranteed
    columns = np.stack([scores, 10 * scores], axis=1)
    np.testing.assert_array_equal(conformal_quantile(columns, 0.5), [5.0, 50.0])  # per column


def test_coverage_on_exchangeable_data_meets_the_nominal_level():
    rng = np.random.default_rng(0)
    levels = (0.5, 0.8, 0.9, 0.95)
    achieved = []
    for _ in range(40):  # coverage holds on average over calibration draws
        observed = rng.normal(size=(2000, 10, 4, 3)).cumsum(axis=1) * rng.uniform(1, 20, size=(2000, 1, 1, 1))
        scale = make_scale("speed5", 1.0)(observed)
        errors = np.abs(rng.standard_t(4, size=(2000, 3, 4))) * scale[:, None, :]  # grows with speed
        quantiles = calibrate(errors[:1000], scale[:1000], levels)
        coverage, _ = coverage_and_width(errors[1000:], scale[1000:], quantiles)
        achieved.append(coverage.mean(axis=1))
    mean = np.mean(achieved, axis=0)
    assert np.all(mean >= np.array(levels) - 0.005) and np.all(mean <= np.array(levels) + 0.02)


def test_adaptive_radii_are_tighter_than_fixed_ones_where_errors_follow_speed():
    rng = np.random.default_rng(1)
    observed = rng.normal(size=(4000, 10, 4, 3)).cumsum(axis=1) * rng.uniform(1, 20, size=(4000, 1, 1, 1))
    scale = make_scale("speed5", 1.0)(observed)
    errors = np.abs(rng.normal(size=(4000, 3, 4))) * scale[:, None, :]
    widths = {}
    for kind in ("fixed", "speed5"):
        s = make_scale(kind, 1.0)(observed)
        coverage, width = coverage_and_width(errors[2000:], s[2000:], calibrate(errors[:2000], s[:2000], (0.9,)))
        assert abs(coverage.mean() - 0.9) < 0.02
        widths[kind] = width.mean()
    assert widths["speed5"] < 0.95 * widths["fixed"]


def test_calibrating_an_angle_model_is_refused_with_the_reason(angle_models_dir):
    from model.calibrate import main

    with pytest.raises(SystemExit) as refusal:
        main([str(angle_models_dir / "h36m-fresh-expmap-t10.onnx")])
    assert "expmap model" in str(refusal.value)


def test_a_held_out_predictor_that_trained_on_its_subject_is_refused(tmp_path, capsys):
    from model.calibrate import main
    from service.settings import BUNDLED_MODELS
    from tests.conftest import require_data

    require_data("h36m", "S11")
    for suffix in (".onnx", ".json"):
        (tmp_path / f"h36m-small-t10{suffix}").write_bytes((BUNDLED_MODELS / f"h36m-small-t10{suffix}").read_bytes())
    with pytest.raises(SystemExit) as refusal:
        main([str(tmp_path / "h36m-small-t10.onnx"), "--held-out", f"S1={BUNDLED_MODELS / 'h36m-small-t10.onnx'}"])
    assert refusal.value.code == 2 and "trained on S1" in capsys.readouterr().err
    card = (tmp_path / "h36m-small-t10.json").read_text()
    assert card == (BUNDLED_MODELS / "h36m-small-t10.json").read_text()  # nothing changed


def _copy_models(folder, *names):
    from service.settings import BUNDLED_MODELS

    for name in names:
        for suffix in (".onnx", ".json"):
            (folder / f"{name}{suffix}").write_bytes((BUNDLED_MODELS / f"{name}{suffix}").read_bytes())


def test_carried_radii_are_the_sources_cross_person_radii_in_the_file_and_beside_it(tmp_path):
    import json

    import onnx

    from model.calibrate import main

    _copy_models(tmp_path, "h36m-small-t10", "h36m-ensemble-t10")
    source_card = json.loads((tmp_path / "h36m-small-t10.json").read_text())
    labels = source_card["calibration"]["predicted_by"]
    labels["S11 (validation split)"] = "service/models/h36m-small-t10.onnx (trained on S1 S6 S7 S8 S9)"  # itself
    (tmp_path / "h36m-small-t10.json").write_text(json.dumps(source_card))
    main([str(tmp_path / "h36m-ensemble-t10.onnx"), "--carry", str(tmp_path / "h36m-small-t10.onnx")])
    card = json.loads((tmp_path / "h36m-ensemble-t10.json").read_text())
    embedded = json.loads({p.key: p.value for p in onnx.load(str(tmp_path / "h36m-ensemble-t10.onnx"))
                           .metadata_props}["card"])
    assert embedded == card
    weights = source_card["training"]["weights"]
    source = source_card["calibration"]
    predicted_by = card["calibration"].pop("predicted_by")
    assert predicted_by == source.pop("predicted_by") | {"S11 (validation split)": (
        f"h36m-small-t10's weights {weights['file']} (sha256 {weights['sha256']}) (trained on S1 S6 S7 S8 S9)")}
    assert card["calibration"] == source | {"carried_from": {
        "model": "h36m-small-t10", "trained_on": source_card["training"]["data"]["folders"],
        "weights": weights["file"], "weights_sha256": weights["sha256"]}}


def test_radii_carried_from_a_model_that_left_its_validation_subject_out(tmp_path):
    import json

    from model.calibrate import main

    _copy_models(tmp_path, "h36m-small-t10", "h36m-ensemble-t10")  # the all-subject fit, and a held-out model
    main([str(tmp_path / "h36m-small-t10.onnx"), "--carry", str(tmp_path / "h36m-ensemble-t10.onnx")])
    card = json.loads((tmp_path / "h36m-small-t10.json").read_text())
    assert card["calibration"]["carried_from"]["trained_on"] == ["S1", "S6", "S7", "S8", "S9"]
    assert card["calibration"]["carried_from"]["model"] == "h36m-ensemble-t10"


@pytest.mark.parametrize("source_trained_on, reason", [
    (None, "horizon 10 against 25"),
    (["S1", "S6", "S7", "S8", "S9", "S11"], "trained on S11, where its radii were calibrated"),
])
def test_radii_that_say_nothing_about_a_new_person_or_this_forecast_are_not_carried(tmp_path, capsys,
                                                                                    source_trained_on, reason):
    import json

    from model.calibrate import main

    source = "h36m-small-t10" if source_trained_on is None else "h36m-small-t25-mirrored"
    _copy_models(tmp_path, "h36m-small-t25", source)
    if source_trained_on is not None:  # a source whose S11 radii are in-sample
        card = json.loads((tmp_path / f"{source}.json").read_text())
        card["training"]["data"]["folders"] = source_trained_on
        card["calibration"].pop("predicted_by")  # calibrated on S11 alone
        (tmp_path / f"{source}.json").write_text(json.dumps(card))
    target = tmp_path / "h36m-small-t25.onnx"
    before = target.with_suffix(".json").read_bytes(), target.read_bytes()
    with pytest.raises(SystemExit) as refusal:
        main([str(target), "--carry", str(tmp_path / f"{source}.onnx")])
    assert refusal.value.code == 2 and reason in capsys.readouterr().err
    assert (target.with_suffix(".json").read_bytes(), target.read_bytes()) == before


@pytest.mark.slow
def test_world_only_recalibration_keeps_the_model_frame_radii_and_names_the_root_path(tmp_path, data_root):
    import json

    from model.calibrate import main
    from service.settings import BUNDLED_MODELS

    _copy_models(tmp_path, "h36m-ensemble-t10", "h36m-root-path")
    before = json.loads((tmp_path / "h36m-ensemble-t10.json").read_text())["calibration"]
    main([str(tmp_path / "h36m-ensemble-t10.onnx"), "--world-only", "--root-path",
          str(BUNDLED_MODELS / "h36m-root-path.onnx"), "--data-root", str(data_root)])
    after = json.loads((tmp_path / "h36m-ensemble-t10.json").read_text())["calibration"]
    assert {k: v for k, v in after.items() if k != "world"} == {k: v for k, v in before.items() if k != "world"}
    assert after["world"]["root_path"].startswith("h36m-root-path (trained on S1") and after["world"]["windows"] > 1000
    assert after["world"]["predicted_by"] == {"S11 (validation split)": f"{tmp_path / 'h36m-ensemble-t10.onnx'} "
                                                                       f"(trained on S1 S6 S7 S8 S9)"}


def test_a_joined_forecast_takes_its_opening_frames_radii_from_the_network_that_predicts_them():
    import json

    from model.calibrate import radii_for, spliced_calibration
    from service.settings import BUNDLED_MODELS

    first = json.loads((BUNDLED_MODELS / "h36m-small-t10.json").read_text())  # radii calibrated across people
    joined = json.loads((BUNDLED_MODELS / "h36m-small-t25-joined.json").read_text())
    calibration = joined["calibration"]
    with pytest.raises(ValueError, match="not of the network that opens"):  # it opens with the all-subject fit
        spliced_calibration(joined, first, "h36m-small-t10")
    joined["joined"]["first_frames"]["weights"]["sha256"] = radii_for(first)  # as the held-out joined forecast
    spliced = spliced_calibration(joined, first, "h36m-small-t10")
    quantiles, own = np.array(spliced["quantiles"]), np.array(calibration["quantiles"])
    np.testing.assert_array_equal(quantiles[:, :10], np.array(first["calibration"]["quantiles"]))
    np.testing.assert_array_equal(quantiles[:, 10:], own[:, 10:])
    assert spliced["strengths"] == first["calibration"]["strengths"] + calibration["strengths"][10:]
    assert spliced["first_frames_from"]["predicted_by"] == first["calibration"]["predicted_by"]
    del first["calibration"]["predicted_by"]
    with pytest.raises(ValueError, match="not calibrated across people"):
        spliced_calibration(joined, first, "h36m-small-t10")
    with pytest.raises(ValueError, match="not a joined forecast"):
        spliced_calibration(first, first, "h36m-small-t10")


def test_first_frames_radii_complete_a_held_out_calibration_and_nothing_else(tmp_path, capsys):
    from model.calibrate import main

    _copy_models(tmp_path, "h36m-small-t25-joined", "h36m-small-t10")
    target = tmp_path / "h36m-small-t25-joined.onnx"
    before = target.read_bytes()
    for extra in ([], ["--world-only", "--held-out", "S1=x.pt"]):
        with pytest.raises(SystemExit) as refusal:
            main([str(target), "--first-frames", str(tmp_path / "h36m-small-t10.onnx"), *extra])
        assert refusal.value.code == 2 and "completes a --held-out calibration" in capsys.readouterr().err
    assert target.read_bytes() == before


def test_a_fixed_strength_scales_every_window_s_radii_by_its_speed_to_that_power():
    from model.calibration import calibration_card
    from service.core.uncertainty import Calibration

    rng = np.random.default_rng(0)
    steps = rng.uniform(0, 20, size=(400, 1, 3, 1)) * np.array([1.0, 0.0, 0.0])  # each joint at its own speed
    observed = np.cumsum(np.repeat(steps, 10, axis=1), axis=1)  # (windows, 10 frames, 3 joints, 3)
    errors = rng.random((400, 2, 3))
    for strength in (0.0, 1.0):
        card = calibration_card(errors, observed, "synthetic", strengths=np.full(2, strength))
        assert card["strengths"] == [strength, strength]
        radii = Calibration.from_card(card).radii(observed.reshape(400, 10, -1), 0.9, 2)
        ratio = radii / (np.abs(steps[:, 0, :, 0]) + 4.0)[:, None, :] ** strength
        np.testing.assert_allclose(ratio, np.broadcast_to(ratio[:1], ratio.shape), rtol=1e-6)  # a quantile x scale


def test_the_worst_person_strength_is_the_one_that_covers_fast_and_calm_people_alike():
    from bench.subject_radii import worst_group_deviation, worst_person_strengths
    from model.calibration import speed_scale

    rng = np.random.default_rng(1)
    speeds = np.repeat([1.0, 4.0, 12.0, 30.0], 300)  # four people, each at their own pace, mm a frame
    groups = np.repeat(np.arange(4), 300)
    steps = speeds[:, None, None, None] * np.array([1.0, 0.0, 0.0])  # every joint at the person's speed
    observed = np.cumsum(np.repeat(np.repeat(steps, 10, axis=1), 3, axis=2), axis=1)  # (windows, 10, 3 joints, 3)
    errors = (speeds + 4.0)[:, None, None] * rng.exponential(size=(1200, 2, 3))  # errors in proportion to the scale
    assert worst_person_strengths(errors, observed, groups).tolist() == [1.0, 1.0]
    scale = speed_scale(observed)
    fixed, proportional = (worst_group_deviation(errors[:, 0] / scale ** s, groups) for s in (0.0, 1.0))
    assert fixed > 0.2 and proportional < 0.03  # fixed radii miss the fastest and calmest people badly
