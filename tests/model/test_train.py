"""mgcn-train and mgcn-eval end to end: a short run writes a checkpoint, resumes, and evaluates."""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from model.checkpoint import compact_checkpoint
from model.evaluate import main as mgcn_eval
from model.train import main as mgcn_train


def run_and_resume(root, out) -> list[dict]:
    common = ["--dataset", "h36m", "--horizon", "10", "--preset", "small", "--actions", "walking",
              "--batch-size", "64", "--stride", "10", "--max-minutes", "2", "--threads", "1", "--out", str(out)]
    if root is not None:
        common += ["--data-root", str(root)]
    mgcn_train(common + ["--epochs", "1"])
    assert (out / "last.pt").exists() and (out / "best.pt").exists()
    mgcn_train(common + ["--epochs", "2", "--resume"])
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_train_resume_and_evaluate_on_synthetic_files(synthetic_root, tmp_path, capsys):
    log = run_and_resume(synthetic_root, tmp_path / "run")
    assert [r["epoch"] for r in log] == [1, 2]
    assert log[1]["seconds"] > log[0]["seconds"] and log[0]["lr"] == 5e-4 and log[1]["lr"] == pytest.approx(4.8e-4)
    out = tmp_path / "eval.json"
    mgcn_eval([str(tmp_path / "run" / "best.pt"), "--folder", "S11", "--data-root", str(synthetic_root),
               "--protocols", "srnn8", "256", "--json", str(out)])
    results = json.loads(out.read_text())["results"]
    assert results["srnn8"]["walking"]["windows"] == 8 and results["256"]["walking"]["windows"] == 256
    assert results["srnn8"]["eating"] == {"missing": True}
    assert "| walking |" in capsys.readouterr().out


@pytest.mark.slow
def test_one_epoch_on_one_real_action_within_two_minutes(data_root, tmp_path):
    log = run_and_resume(None, tmp_path / "run")
    assert len(log) == 2 and all(np.isfinite(r["val_mpjpe_mm"]) for r in log)
    assert log[1]["train_loss_mm"] < log[0]["train_loss_mm"]  # the resumed epoch goes on learning


@pytest.mark.slow
def test_resume_lr_rescales_the_rest_of_the_schedule_across_later_resumes(synthetic_root, tmp_path):
    out = tmp_path / "run"
    common = ["--dataset", "h36m", "--horizon", "10", "--preset", "small", "--actions", "walking", "--batch-size",
              "64", "--stride", "10", "--threads", "1", "--data-root", str(synthetic_root), "--out", str(out)]
    mgcn_train(common + ["--epochs", "1"])
    mgcn_train(common + ["--epochs", "2", "--resume", "--resume-lr", "1e-4"])
    mgcn_train(common + ["--epochs", "3", "--resume"])  # a later resume keeps the rescaled schedule
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [r["lr"] for r in log] == pytest.approx([5e-4, 1e-4 * 0.96, 1e-4 * 0.96])


@pytest.mark.slow
def test_a_resumed_run_reads_its_own_dataset_not_the_command_line(synthetic_root, tmp_path, capsys):
    out = tmp_path / "run"
    common = ["--preset", "small", "--actions", "walking", "--batch-size", "64", "--stride", "10", "--threads", "1",
              "--data-root", str(synthetic_root), "--out", str(out)]
    mgcn_train(common + ["--dataset", "h36m", "--epochs", "1"])
    mgcn_train(common + ["--dataset", "cmu", "--epochs", "2", "--resume"])  # the root holds no CMU data
    assert "resuming with the run's dataset='h36m' (not 'cmu')" in capsys.readouterr().out
    assert len((out / "log.jsonl").read_text().splitlines()) == 2


def test_a_resumed_run_keeps_its_network_loss_and_the_override_that_made_it(synthetic_root, tmp_path):
    import torch

    out = tmp_path / "run"
    common = ["--preset", "small", "--actions", "walking", "--batch-size", "64", "--stride", "10", "--threads", "1",
              "--data-root", str(synthetic_root), "--out", str(out)]
    mgcn_train(common + ["--epochs", "1", "--override", "feature_dim=32", "--observed-weight", "0",
                         "--weight-decay", "0.01"])
    mgcn_train(common + ["--epochs", "2", "--resume"])  # none of these flags on the command line
    saved = torch.load(out / "last.pt", weights_only=False)
    assert saved["epoch"] == 2 and saved["config"]["feature_dim"] == 32
    assert saved["args"]["override"] == ["feature_dim=32"]  # what an exported card's "arguments" then say
    assert saved["args"]["observed_weight"] == 0.0
    assert saved["args"]["weight_decay"] == 0.01
    assert [group["weight_decay"] for group in saved["optimizer"]["param_groups"]] == [0.01, 0.0]


@pytest.mark.slow
def test_train_folders_choose_the_subjects_and_a_resume_keeps_them(synthetic_root, tmp_path, capsys):
    common = ["--preset", "small", "--actions", "walking", "--batch-size", "64", "--stride", "10", "--threads", "1",
              "--data-root", str(synthetic_root)]
    mgcn_train(common + ["--epochs", "1", "--out", str(tmp_path / "five")])
    five = capsys.readouterr().out
    mgcn_train(common + ["--epochs", "1", "--train-folders", "S1", "S6", "--out", str(tmp_path / "two")])
    two = capsys.readouterr().out
    windows = [int(text.split(" training windows")[0].split()[-1]) for text in (five, two)]
    assert 0 < windows[1] < windows[0] / 2  # two of the five subjects' equal-length recordings
    mgcn_train(common + ["--epochs", "2", "--resume", "--out", str(tmp_path / "two")])
    assert f"{windows[1]} training windows" in capsys.readouterr().out
    best = torch.load(tmp_path / "two" / "best.pt", map_location="cpu", weights_only=False)
    assert best["args"]["train_folders"] == ["S1", "S6"]


@pytest.mark.slow
def test_two_phases_double_the_training_windows_and_a_resume_keeps_them(synthetic_root, tmp_path, capsys):
    out = tmp_path / "run"
    common = ["--preset", "small", "--actions", "walking", "--batch-size", "64", "--stride", "10", "--threads", "1",
              "--data-root", str(synthetic_root), "--out", str(out)]
    mgcn_train(common + ["--epochs", "1"])
    one = capsys.readouterr().out
    mgcn_train(common + ["--epochs", "1", "--phases", "2"])
    two = capsys.readouterr().out
    windows = [int(text.split(" training windows")[0].split()[-1]) for text in (one, two)]
    assert windows[1] >= 2 * windows[0] - 10  # the odd phase of each file has up to one frame fewer
    mgcn_train(common + ["--epochs", "2", "--resume"])
    assert f"{windows[1]} training windows" in capsys.readouterr().out


def test_an_angle_model_trains_on_exp_maps_and_is_scored_by_mae_and_fk(synthetic_root, tmp_path, capsys):
    out = tmp_path / "angles"
    mgcn_train(["--dataset", "h36m", "--horizon", "10", "--preset", "small", "--representation", "expmap",
                "--actions", "walking", "--epochs", "1", "--batch-size", "64", "--stride", "10", "--mirror", "0",
                "--threads", "1", "--data-root", str(synthetic_root), "--out", str(out)])
    (record,) = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert np.isfinite(record["val_mae_rad"]) and np.isfinite(record["train_loss_rad"])
    results_path = tmp_path / "eval.json"
    mgcn_eval([str(out / "best.pt"), "--folder", "S11", "--data-root", str(synthetic_root), "--protocols", "srnn8",
               "--json", str(results_path)])
    walking = json.loads(results_path.read_text())["results"]["srnn8"]["walking"]
    assert set(walking["model"]) == {"mae", "mae_wrapped", "fk"}
    mae = walking["model"]["mae"]
    assert 0 < mae["80"] < mae["400"]  # errors grow with the horizon, for the model as for any forecast
    assert "Euler-angle MAE" in capsys.readouterr().out


@pytest.mark.slow
def test_an_angle_model_refuses_mirroring(synthetic_root, tmp_path):
    with pytest.raises(SystemExit, match="mirroring"):
        mgcn_train(["--dataset", "h36m", "--horizon", "10", "--representation", "expmap", "--mirror", "0.5",
                    "--data-root", str(synthetic_root), "--out", str(tmp_path / "run")])


@pytest.mark.slow
def test_init_fine_tunes_from_a_checkpoint_and_a_teacher_must_cover_the_horizon(synthetic_root, tmp_path):
    import torch

    from model.checkpoint import load_checkpoint

    common = ["--dataset", "h36m", "--preset", "small", "--actions", "walking", "--batch-size", "64", "--stride", "10",
              "--threads", "1", "--epochs", "1", "--data-root", str(synthetic_root)]
    mgcn_train(common + ["--horizon", "10", "--out", str(tmp_path / "first")])
    source = tmp_path / "first" / "best.pt"
    tuned = tmp_path / "tuned"
    # learning rate 0: the weights stay those of --init (batch-norm statistics still adapt), the teacher in the loss
    mgcn_train(common + ["--horizon", "10", "--init", str(source), "--teacher", str(source), "--lr", "0",
                         "--ema", "0.9", "--out", str(tuned)])
    before, after = torch.load(source, weights_only=False), torch.load(tuned / "best.pt", weights_only=False)
    weights = [name for name, _ in load_checkpoint(source)[0].named_parameters()]
    assert weights and all(torch.equal(before["model"][n], after["model"][n]) for n in weights)
    assert after["args"]["teacher"] == [str(source)]
    with pytest.raises(SystemExit, match="fewer than 25"):
        mgcn_train(common + ["--horizon", "25", "--teacher", str(source), "--out", str(tmp_path / "long")])
    with pytest.raises(SystemExit, match="fixes the network"):
        mgcn_train(common + ["--horizon", "25", "--init", str(source), "--out", str(tmp_path / "other")])


@pytest.mark.slow
@pytest.mark.parametrize("processes", [1, 2])
def test_sigterm_stops_a_run_after_its_batch_with_a_checkpoint_that_resumes(synthetic_root, tmp_path, processes):
    """With data parallelism the signal reaches the leader only; its stop vote stops the follower at the same batch."""
    import torch

    out = tmp_path / "run"
    log_path = out / "log.jsonl"
    common = ["--dataset", "h36m", "--horizon", "10", "--preset", "small", "--actions", "walking", "--batch-size",
              "64", "--stride", "10", "--threads", str(processes), "--processes", str(processes), "--data-root",
              str(synthetic_root), "--out", str(out)]
    run = subprocess.Popen([sys.executable, "-c", "import sys; from model.train import main; main(sys.argv[1:])",
                            *common, "--epochs", "500"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           cwd=os.getcwd())
    deadline = time.monotonic() + 180
    while not (log_path.exists() and log_path.read_text().strip()) and time.monotonic() < deadline:
        assert run.poll() is None, run.stdout.read()
        time.sleep(0.2)
    run.send_signal(signal.SIGTERM)
    output, _ = run.communicate(timeout=180)
    assert run.returncode == 0, output
    assert "stopped after SIGTERM; resume with --resume" in output
    epochs = [json.loads(line)["epoch"] for line in log_path.read_text().splitlines()]
    assert 1 <= len(epochs) < 500 and epochs == list(range(1, len(epochs) + 1))
    last = torch.load(out / "last.pt", weights_only=False)
    assert last["epoch"] == epochs[-1] and len(last["rng_ranks"]) == processes
    assert last["hardware"].endswith(f"{processes} x 1 threads")
    mgcn_train(["--resume", "--out", str(out), "--data-root", str(synthetic_root), "--epochs", str(epochs[-1] + 1),
                "--processes", str(processes)])
    assert json.loads(log_path.read_text().splitlines()[-1])["epoch"] == epochs[-1] + 1


@pytest.mark.slow
@pytest.mark.parametrize("windows", [[], ["--phases", "2", "--speed", "0.1"]], ids=["25fps", "speed"])
def test_a_run_stopped_inside_an_epoch_resumes_at_its_next_batch_as_if_never_stopped(synthetic_root, tmp_path,
                                                                                    capsys, windows):
    """The stopped run's weights, averaged weights and epoch loss end equal to those of a run that went straight
    through: the rest of the epoch is trained in the same shuffled order, with the same RNG (the speed range's
    rates included)."""
    import torch

    common = ["--dataset", "h36m", "--horizon", "10", "--preset", "small", "--actions", "walking", "--batch-size",
              "32", "--stride", "10", "--threads", "1", "--epochs", "1", "--ema", "0.9", "--mirror", "0.5",
              "--data-root", str(synthetic_root), *windows]
    mgcn_train(common + ["--out", str(tmp_path / "straight")])
    stopped = tmp_path / "stopped"
    mgcn_train(common + ["--out", str(stopped), "--max-minutes", "1e-9"])  # the budget ends after the first batch
    halfway = torch.load(stopped / "last.pt", weights_only=False)
    assert halfway["epoch"] == 1 and halfway["next_batch"] == 1
    mgcn_train(["--resume", "--out", str(stopped), "--threads", "1", "--data-root", str(synthetic_root)])
    assert "in epoch 1 after its batch 1" in capsys.readouterr().out
    straight, resumed = (torch.load(tmp_path / run / "last.pt", weights_only=False) for run in ("straight", "stopped"))
    assert "next_batch" not in resumed
    for part in ("model", "training_model"):
        assert all(torch.equal(straight[part][name], resumed[part][name]) for name in straight[part])
    logs = [[json.loads(line) for line in (tmp_path / run / "log.jsonl").read_text().splitlines()]
            for run in ("straight", "stopped")]
    assert [r["complete"] for r in logs[1]] == [False, True] and logs[1][-1]["epoch"] == 1
    assert logs[1][-1]["train_loss_mm"] == pytest.approx(logs[0][-1]["train_loss_mm"], rel=1e-9)


@pytest.mark.slow
def test_a_compact_checkpoint_resumes_the_stopped_epoch_at_its_next_batch_on_the_same_schedule(synthetic_root,
                                                                                             tmp_path, capsys):
    """mgcn-checkpoint compact keeps float16 weights, no optimiser, and the place in the stopped epoch; the
    resumed run goes on at its next batch in the same order, at the scheduled rate after a warm-up, and ends on
    the schedule's last step."""
    common = ["--dataset", "h36m", "--horizon", "10", "--preset", "small", "--actions", "walking", "--batch-size",
              "32", "--stride", "10", "--threads", "1", "--epochs", "2", "--ema", "0.9", "--schedule", "cosine",
              "--data-root", str(synthetic_root)]
    run = tmp_path / "run"
    mgcn_train(common + ["--out", str(run), "--max-minutes", "1e-9"])  # stops after the first batch
    steps_per_epoch = int(capsys.readouterr().out.split(" training windows")[0].split()[-1]) // 32
    full = torch.load(run / "last.pt", weights_only=False)
    compact_checkpoint(run / "last.pt", run / "last.pt")
    compact = torch.load(run / "last.pt", weights_only=False)
    assert "optimizer" not in compact and compact["next_batch"] == 1 and compact["epoch"] == 1
    assert compact["scheduler"] == full["scheduler"] and torch.equal(compact["shuffle_state"], full["shuffle_state"])
    assert {v.dtype for v in compact["model"].values() if v.is_floating_point()} == {torch.float16}
    assert (run / "last.pt").stat().st_size < 0.5 * len(pickle.dumps(full))
    mgcn_train(["--resume", "--out", str(run), "--threads", "1", "--data-root", str(synthetic_root)])
    out = capsys.readouterr().out
    assert "in epoch 1 after its batch 1" in out and "the optimiser's state is rebuilt" in out
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [(r["epoch"], r["complete"]) for r in log] == [(1, False), (1, True), (2, True)]
    assert all(np.isfinite(r["train_loss_mm"]) for r in log)
    assert torch.load(run / "last.pt", weights_only=False)["scheduler"]["last_epoch"] == 2 * steps_per_epoch


@pytest.mark.slow
def test_a_compact_checkpoint_over_its_limit_keeps_the_averaged_weights_alone_and_still_resumes(synthetic_root,
                                                                                               tmp_path, capsys):
    """Where two float16 copies of the weights exceed the limit the live copy goes (the resume starts it from
    the average); where even one does, the compact is refused and nothing is written."""
    common = ["--dataset", "h36m", "--horizon", "10", "--preset", "small", "--actions", "walking", "--batch-size",
              "32", "--stride", "10", "--threads", "1", "--epochs", "1", "--ema", "0.9",
              "--data-root", str(synthetic_root)]
    run = tmp_path / "run"
    mgcn_train(common + ["--out", str(run), "--max-minutes", "1e-9"])
    both = compact_checkpoint(run / "last.pt", tmp_path / "both.pt").stat().st_size
    with pytest.raises(ValueError, match="averaged weights alone"):
        compact_checkpoint(run / "last.pt", tmp_path / "refused.pt", limit=both // 4)
    assert not (tmp_path / "refused.pt").exists()
    compact_checkpoint(run / "last.pt", run / "last.pt", limit=both - 1)
    compact = torch.load(run / "last.pt", weights_only=False)
    assert compact["training_model"] is None and (run / "last.pt").stat().st_size < 0.6 * both
    mgcn_train(["--resume", "--out", str(run), "--threads", "1", "--data-root", str(synthetic_root)])
    assert "the live weights start from them" in capsys.readouterr().out
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [(r["epoch"], r["complete"]) for r in log] == [(1, False), (1, True)]
    assert np.isfinite(log[-1]["train_loss_mm"])


@pytest.mark.slow
def test_a_stopped_epoch_starts_over_when_the_training_set_changed_before_the_resume(synthetic_root, tmp_path,
                                                                                     capsys):
    import torch

    out = tmp_path / "run"
    common = ["--dataset", "h36m", "--horizon", "10", "--preset", "small", "--actions", "walking", "--batch-size",
              "32", "--stride", "10", "--threads", "1", "--epochs", "1", "--data-root", str(synthetic_root)]
    mgcn_train(common + ["--out", str(out), "--max-minutes", "1e-9"])
    assert torch.load(out / "last.pt", weights_only=False)["next_batch"] == 1
    (synthetic_root / "h36m" / "S1" / "walking_2.txt.gz").unlink()  # a file gone from the shared data
    mgcn_train(["--resume", "--out", str(out), "--threads", "1", "--data-root", str(synthetic_root)])
    assert "the epoch starts over" in capsys.readouterr().out
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [(r["epoch"], r["complete"]) for r in log] == [(1, False), (1, True)]


def test_a_negative_observed_weight_is_refused_before_anything_runs(tmp_path, capsys):
    with pytest.raises(SystemExit):
        mgcn_train(["--observed-weight", "-1", "--out", str(tmp_path / "run")])
    assert "--observed-weight must be 0 or more" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_speed_range_is_refused_without_both_samplings_or_out_of_range_or_for_angles(synthetic_root, tmp_path,
                                                                                       capsys):
    common = ["--actions", "walking", "--threads", "1", "--data-root", str(synthetic_root), "--out",
              str(tmp_path / "run")]
    for flags, message in ((["--speed", "0.1"], "give --phases 2 too"),
                           (["--speed", "0.7", "--phases", "2"], "--speed must be between 0 and 0.5")):
        with pytest.raises(SystemExit):
            mgcn_train(common + flags)
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit, match="interpolates positions"):
        mgcn_train(common + ["--representation", "expmap", "--speed", "0.1", "--phases", "2"])
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_a_speed_range_trains_on_a_window_at_every_50fps_frame_and_a_resume_keeps_it(synthetic_root, tmp_path,
                                                                                     capsys):
    import torch

    out = tmp_path / "run"
    common = ["--preset", "small", "--actions", "walking", "--batch-size", "64", "--stride", "10", "--threads", "1",
              "--data-root", str(synthetic_root), "--out", str(out)]
    mgcn_train(common + ["--epochs", "1", "--phases", "2"])
    both = int(capsys.readouterr().out.split(" training windows")[0].split()[-1])
    mgcn_train(common + ["--epochs", "1", "--phases", "2", "--speed", "0.2"])
    fast = int(capsys.readouterr().out.split(" training windows")[0].split()[-1])
    # 10 training recordings of 420 rows at 50 fps (210 frames in each 25 fps sampling); windows of 20 frames
    # every 10 rows, of which the fastest rate reads 47 rows of 50 fps
    assert (both, fast) == (10 * 2 * ((210 - 20) // 10 + 1), 10 * ((420 - 47) // 10 + 1))
    mgcn_train(common + ["--epochs", "2", "--resume"])
    assert f"{fast} training windows" in capsys.readouterr().out
    assert torch.load(out / "last.pt", weights_only=False)["args"]["speed"] == 0.2
