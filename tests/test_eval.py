"""``raydata eval``: the Default/Variant protocol through the scripted expert and a tiny trained checkpoint."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("robosuite")
torch = pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

from raydata.cli import main  # noqa: E402
from raydata.evaluate import EvalError, ExpertPolicy, evaluate  # noqa: E402
from raydata.geometry import camera_center, patch_rays, project_points  # noqa: E402
from raydata.sim.collect import collect  # noqa: E402
from raydata.sim.perturb import azimuth_elevation_distance  # noqa: E402
from raydata.store import StoreReader  # noqa: E402
from raydata.store import format as fmt  # noqa: E402
from raydata.train.config import preset  # noqa: E402
from raydata.train.loop import train  # noqa: E402
from raydata.train.rollout import Policy  # noqa: E402

CAMS = ["agentview", "sideview", "robot0_eye_in_hand"]
STATIC = ["agentview", "sideview"]


@pytest.fixture(scope="module")
def expert_result():
    return evaluate(ExpertPolicy(CAMS, (32, 32)), "Lift", episodes=1, seed=3)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A tiny RayViT checkpoint trained for 2 steps on one collected Lift demo (robot-base world frame)."""
    d = tmp_path_factory.mktemp("eval")
    collect("Lift", 1, d / "lift.zarr", cameras=["agentview", "robot0_eye_in_hand"], size=(32, 32), patch_size=16)
    cfg = preset("tiny")
    cfg.data.store, cfg.run.out = str(d / "lift.zarr"), str(d / "run")
    cfg.optim.steps, cfg.optim.batch_size = 2, 4
    train(cfg)
    return d


@pytest.mark.slow
def test_scripted_expert_succeeds_under_default_and_variant_cameras(expert_result):
    d = expert_result.to_dict()
    assert d["conditions"]["default"]["success_rate"] == 1.0
    assert d["conditions"]["variant"]["success_rate"] == 1.0
    assert d["drop"] == 0.0
    default, variant = expert_result.records
    assert default.perturbation == {} and set(variant.perturbation) == set(STATIC)  # eye-in-hand is not perturbed
    assert 0 < default.steps < d["max_steps"]


@pytest.mark.slow
def test_variant_cameras_are_orbited_by_the_recorded_perturbation(expert_result):
    obs_d, obs_v = expert_result.first_observation["default"], expert_result.first_observation["variant"]
    variant = expert_result.records[1]
    for cam in STATIC:
        p = variant.perturbation[cam]
        assert abs(p["azimuth_deg"]) <= 20 and abs(p["elevation_deg"]) <= 10 and abs(p["distance_scale"] - 1) <= 0.1
        look_at = np.asarray(variant.look_at[cam])
        # The robot base is only translated/yawed from MuJoCo's world, so azimuth about z and elevation
        # differences are the same in the stored frame.
        az0, el0, r0 = azimuth_elevation_distance(camera_center(obs_d.cam_from_world[cam]) - look_at)
        az1, el1, r1 = azimuth_elevation_distance(camera_center(obs_v.cam_from_world[cam]) - look_at)
        assert (az1 - az0 + 180) % 360 - 180 == pytest.approx(p["azimuth_deg"], abs=1e-6)
        assert el1 - el0 == pytest.approx(p["elevation_deg"], abs=1e-6)
        assert r1 / r0 == pytest.approx(p["distance_scale"], rel=1e-9)
        K = obs_v.intrinsics[cam]
        for obs in (obs_d, obs_v):  # the look-at point is on the optical axis before and after
            uv, depth = project_points(obs.intrinsics[cam], obs.cam_from_world[cam], look_at[None])
            np.testing.assert_allclose(uv[0], K[:2, 2], atol=1e-6)
            assert depth[0] > 0
        np.testing.assert_array_equal(obs_d.intrinsics[cam], K)
        assert np.abs(obs_d.images[cam].astype(int) - obs_v.images[cam]).mean() > 5  # the picture changed
    # Episode 0 of both conditions starts from the same placement: the eye-in-hand view is identical.
    hand = "robot0_eye_in_hand"
    np.testing.assert_allclose(obs_d.cam_from_world[hand], obs_v.cam_from_world[hand], atol=1e-12)
    np.testing.assert_array_equal(obs_d.images[hand], obs_v.images[hand])


@pytest.mark.slow
def test_trained_checkpoint_end_to_end_sees_perturbed_rays(run_dir, tmp_path, monkeypatch):
    seen: list[tuple[dict, dict, np.ndarray]] = []
    original = Policy.rays

    def spy(self, intrinsics, cam_from_world):  # records what the model is given; computes as usual
        rays = original(self, intrinsics, cam_from_world)
        seen.append(({c: np.copy(k) for c, k in intrinsics.items()}, {c: np.copy(t) for c, t in cam_from_world.items()},
                     rays))
        return rays

    monkeypatch.setattr(Policy, "rays", spy)
    res = CliRunner().invoke(main,
                             ["eval", "--checkpoint", str(run_dir / "run"), "--episodes", "1", "--max-steps", "10",
                                    "--seed", "1", "--json", "--out", str(tmp_path / "ev"), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.output[res.output.index("{"):])
    assert {"task", "conditions", "drop", "records", "ranges", "world_frame", "figure"} <= set(report)
    assert report["world_frame"] == "robot0_base"
    assert set(report["conditions"]) == {"default", "variant"}
    for c in report["conditions"].values():
        assert {"success_rate", "successes", "episodes", "mean_steps"} <= set(c) and c["episodes"] == 1
    assert [r["condition"] for r in report["records"]] == ["default", "variant"]
    assert all(r["steps"] == 10 and r["replans"] == 1 for r in report["records"])  # one 10-action chunk, open loop
    assert (tmp_path / "ev" / "eval_cameras.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "ev" / "eval.json").read_text())["drop"] == report["drop"]

    (K_d, T_d, rays_d), (K_v, T_v, rays_v) = seen  # one re-plan per episode; cameras sorted as trained
    cams = ["agentview", "robot0_eye_in_hand"]
    # Rays come from the cameras the policy saw; under Default, the static camera's equal the training store's.
    for rays, K, T in ((rays_d, K_d, T_d), (rays_v, K_v, T_v)):
        for i, cam in enumerate(cams):
            # rounded to the training store's compact-ray step, as the rays the policy was trained on
            np.testing.assert_allclose(rays[i], patch_rays(K[cam], T[cam], 32, 32, 16), atol=fmt.RAY_QUANTUM / 2 + 1e-7)
    store_rays = StoreReader(run_dir / "lift.zarr").rays("agentview", 0, 1)[0]
    np.testing.assert_allclose(rays_d[0], store_rays, atol=1e-6)
    assert np.abs(rays_v[0] - rays_d[0]).max() > 0.05  # the perturbed camera's rays differ
    np.testing.assert_allclose(rays_v[1], rays_d[1], atol=1e-6)  # eye-in-hand: same placement, same pose
    np.testing.assert_allclose(np.asarray(report["records"][1]["cam_from_world"]["agentview"]), T_v["agentview"])


def test_unknown_task_is_one_clear_error():
    res = CliRunner().invoke(main, ["eval", "--expert", "--task", "Juggle"])
    assert res.exit_code == 1
    assert "unknown task 'Juggle'" in res.output and "Lift" in res.output


def test_missing_checkpoint_is_one_clear_error(tmp_path):
    res = CliRunner().invoke(main, ["eval", "--checkpoint", str(tmp_path / "nope")])
    assert res.exit_code == 1
    assert "checkpoint" in res.output and "not found" in res.output and "Traceback" not in res.output


@pytest.mark.parametrize("option", [["--cameras", "agentview"], ["--size", "64x64"]])
def test_expert_only_options_with_a_checkpoint_are_one_clear_error(tmp_path, option):
    (tmp_path / "last.pt").write_bytes(b"")  # never loaded: the option is refused first
    res = CliRunner().invoke(main, ["eval", "--checkpoint", str(tmp_path), *option])
    assert res.exit_code == 1 and "apply to --expert only" in res.output and "Traceback" not in res.output


def test_checkpoint_and_expert_are_exclusive(tmp_path):
    res = CliRunner().invoke(main, ["eval", "--expert", "--checkpoint", str(tmp_path)])
    assert res.exit_code == 2 and "exactly one" in res.output


@pytest.mark.slow
def test_checkpoint_camera_the_env_lacks_is_one_clear_error(run_dir, tmp_path):
    from raydata.train.checkpoint import load_checkpoint, save_checkpoint

    ckpt = load_checkpoint(run_dir / "run" / "checkpoints" / "last.pt")
    meta = ckpt["meta"]
    meta["cameras"] = ["agentview", "wrist_cam"]
    meta["camera_info"]["wrist_cam"] = meta["camera_info"].pop("robot0_eye_in_hand")
    meta["anchor"] = "wrist_cam" if meta["anchor"] else None
    save_checkpoint(tmp_path / "renamed.pt", ckpt)
    res = CliRunner().invoke(main, ["eval", "--checkpoint", str(tmp_path / "renamed.pt"), "--episodes", "1",
                                    "--device", "cpu"])
    assert res.exit_code == 1
    assert "unknown camera 'wrist_cam'" in res.output and "robot0_eye_in_hand" in res.output
    assert "renamed.pt" in res.output and "Traceback" not in res.output


def test_unknown_condition_is_one_clear_error():
    from raydata.evaluate import EvalError

    with pytest.raises(EvalError, match=r"unknown condition\(s\) \['sideways'\]; choose from default, variant"):
        evaluate(ExpertPolicy(CAMS, (32, 32)), "Lift", conditions=["sideways"])


@pytest.mark.slow
def test_world_frame_the_env_lacks_is_one_clear_error():
    from raydata.evaluate import EvalError

    with pytest.raises(EvalError, match=r"world frame 'ground_station', which Lift lacks"):
        evaluate(ExpertPolicy(["agentview"], (32, 32), world_frame="ground_station"), "Lift", episodes=1,
                 conditions=["default"])


@pytest.fixture(scope="module")
def second_run(run_dir):
    """A second tiny checkpoint (rgb encoder) on the same demo, with two kept epoch checkpoints."""
    cfg = preset("tiny")
    cfg.encoder.name = "rgb"
    cfg.data.store, cfg.run.out = str(run_dir / "lift.zarr"), str(run_dir / "run_rgb")
    cfg.optim.steps, cfg.optim.batch_size = 2, 4
    train(cfg)
    return run_dir / "run_rgb"


@pytest.mark.slow
def test_ray_ablation_feeds_the_training_cameras_rays_with_variant_images(run_dir, monkeypatch):
    from raydata.evaluate import TrainedPolicy

    seen = []
    original = Policy.rays

    def spy(self, intrinsics, cam_from_world):
        seen.append({c: np.copy(t) for c, t in cam_from_world.items()})
        return original(self, intrinsics, cam_from_world)

    monkeypatch.setattr(Policy, "rays", spy)
    policy = TrainedPolicy.load(run_dir / "run", device="cpu")
    observed = evaluate(policy, "Lift", episodes=1, conditions=["variant"], seed=1, max_steps=10)
    ablated = evaluate(policy, "Lift", episodes=1, conditions=["variant"], seed=1, max_steps=10, rays="training")
    (T_obs,), (T_abl,) = seen[:1], seen[1:]
    obs_v, abl_v = observed.first_observation["variant"], ablated.first_observation["variant"]
    np.testing.assert_array_equal(obs_v.images["agentview"], abl_v.images["agentview"])  # same perturbed picture
    np.testing.assert_allclose(T_obs["agentview"], obs_v.cam_from_world["agentview"])
    reader = StoreReader(run_dir / "lift.zarr")
    trained_pose = reader.lowdim(fmt.camera_array("agentview", "cam_from_world"))[0]
    np.testing.assert_allclose(T_abl["agentview"], trained_pose, atol=1e-9)  # the training camera's geometry
    assert np.abs(T_obs["agentview"] - trained_pose).max() > 1e-3
    np.testing.assert_allclose(T_abl["robot0_eye_in_hand"], T_obs["robot0_eye_in_hand"], atol=1e-12)  # not perturbed
    assert ablated.to_dict()["rays"] == "training"


def test_training_poses_tell_moving_from_static_and_whether_static_rays_varied(tmp_path):
    from raydata.evaluate import TrainingPoses
    from raydata.train.synthetic import HAND_CAMERA, make_store

    cams = ("agentview", HAND_CAMERA)
    varied = TrainingPoses.from_store(make_store(tmp_path / "v.zarr", episodes=2, frames=4, size=32, cameras=cams),
                                      cams)
    assert varied.moving == [HAND_CAMERA] and varied.static_std["agentview"] > 1e-3 and not varied.static_constant
    one = TrainingPoses.from_store(make_store(tmp_path / "c.zarr", episodes=1, frames=4, size=32, cameras=cams), cams)
    assert one.static_std == {"agentview": 0.0} and one.static_constant  # one placement: never varied
    with pytest.raises(EvalError, match="ray probes need the training store's camera poses: .*gone.zarr"):
        TrainingPoses.from_store(str(tmp_path / "gone.zarr"), cams)


@pytest.mark.slow
def test_ray_probes_swap_in_training_frames_rays(run_dir, monkeypatch):
    """wrist-shuffle: the wrist gets a training frame's pose, not its own; training-pose: the static
    camera gets a training pose, and a protocol-(a) store (one placement) is reported as constant."""
    from raydata.evaluate import TrainedPolicy

    seen = []
    original = Policy.rays

    def spy(self, intrinsics, cam_from_world):
        seen.append({c: np.copy(t) for c, t in cam_from_world.items()})
        return original(self, intrinsics, cam_from_world)

    monkeypatch.setattr(Policy, "rays", spy)
    policy = TrainedPolicy.load(run_dir / "run", device="cpu")
    reader = StoreReader(run_dir / "lift.zarr")
    hand, static = "robot0_eye_in_hand", "agentview"
    trained = {c: reader.lowdim(fmt.camera_array(c, "cam_from_world")) for c in (hand, static)}
    for mode, swapped, kept in (("wrist-shuffle", hand, static), ("training-pose", static, hand)):
        seen.clear()
        res = evaluate(policy, "Lift", episodes=1, conditions=["default"], seed=2, max_steps=30, rays=mode)
        obs = res.first_observation["default"]
        T = seen[0]
        assert min(np.abs(trained[swapped] - T[swapped]).max(axis=(1, 2))) < 1e-9  # one of the training frames
        np.testing.assert_allclose(T[kept], obs.cam_from_world[kept], atol=1e-12)  # the other camera: observed
        assert res.ray_probe == {"moving": [hand], "static_std": {static: 0.0}, "static_constant": True}
        frames = {int(np.argmin(np.abs(trained[swapped] - t[swapped]).max(axis=(1, 2)))) for t in seen}
        # the wrist draws a new training frame at each re-plan; a static camera keeps one per episode
        assert len(seen) > 1 and (len(frames) > 1 if mode == "wrist-shuffle" else len(frames) == 1)
    with pytest.raises(EvalError, match="no training store poses"):
        evaluate(ExpertPolicy(CAMS, (32, 32)), "Lift", episodes=1, rays="wrist-shuffle", max_steps=5)


def test_table_says_a_constant_static_ray_ablation_cannot_detect_ray_use():
    from raydata.eval_compare import STATIC_CONSTANT_NOTE, aggregate, markdown

    cells = ["default", "variant", "variant_training_rays", "default_wrist_shuffle", "default_training_pose"]

    def results(run, probe, rates):
        return [{"job": {"run": run, "task": "Lift", "cell": c, "seed": 0}, "successes": r, "episodes": 10,
                 "ray_probe": probe if c not in ("default", "variant") else None}
                for c, r in zip(cells, rates, strict=True)]

    constant = {"moving": ["robot0_eye_in_hand"], "static_std": {"agentview": 0.0}, "static_constant": True}
    varied = {"moving": ["robot0_eye_in_hand"], "static_std": {"agentview": 0.02}, "static_constant": False}
    rows = results("a", constant, [8, 4, 4, 2, 8]) + results("c", varied, [8, 6, 3, 2, 5])
    report = {"cells": cells, "seeds": [0], "episodes": 10, "tasks": ["Lift"], "runs": ["a", "c"],
              "table": aggregate(rows, ["a", "c"], ["Lift"], [0], cells)}
    assert report["table"]["c"]["Lift"]["training_pose_drop"]["mean"] == pytest.approx(0.3)
    assert report["table"]["c"]["Lift"]["wrist_shuffle_drop"]["mean"] == pytest.approx(0.6)
    table = markdown(report)
    line_a = next(x for x in table.splitlines() if x.startswith("| Lift | a |"))
    line_c = next(x for x in table.splitlines() if x.startswith("| Lift | c |"))
    assert line_a.count("cannot detect †") == 2 and "| 60.0 [17.9] |" in line_a  # the wrist shuffle still counts
    assert "cannot detect" not in line_c and "30.0 [" in line_c
    assert STATIC_CONSTANT_NOTE in table


def test_runs_of_one_row_pool_as_training_seed_replicates():
    from raydata.eval_compare import aggregate, markdown

    cells = ["default", "variant"]
    # three training runs of one arm (successes out of 10 per cell), one of another, one evaluation seed
    rates = {"rgb/s0": (8, 4), "rgb/s1": (6, 2), "rgb/s2": (7, 6), "rayvit/s0": (5, 5)}
    results = [{"job": {"run": run, "task": "Lift", "cell": c, "seed": 0}, "successes": k, "episodes": 10}
               for run, ks in rates.items() for c, k in zip(cells, ks, strict=True)]
    rows = {run: run.split("/")[0] for run in rates}
    table = aggregate(results, list(rates), ["Lift"], [0], cells, rows)
    assert list(table) == ["rgb", "rayvit"]
    rgb = table["rgb"]["Lift"]
    assert rgb["default"]["per_seed"] == pytest.approx([0.8, 0.6, 0.7])
    assert rgb["default"]["std"] == pytest.approx(0.1) and rgb["default"]["episodes"] == 30
    assert rgb["default"]["se"] == pytest.approx(np.sqrt(0.7 * 0.3 / 30))
    assert rgb["drop"]["per_seed"] == pytest.approx([0.4, 0.4, 0.1])  # paired per training run
    assert table["rayvit"]["Lift"]["default"]["per_seed"] == [0.5]
    report = {"cells": cells, "seeds": [0], "episodes": 10, "tasks": ["Lift"], "runs": list(table),
              "replicates": {"rgb": ["rgb/s0", "rgb/s1", "rgb/s2"]}, "table": table}
    text = markdown(report)
    assert "| Lift | rgb | 70.0 ± 10.0 [8.4] |" in text and "3 training runs" in text
    assert "std over training runs x seeds" in text


@pytest.mark.slow
def test_select_best_of_evaluates_each_kept_checkpoint(second_run, tmp_path):
    import shutil

    ckpts = second_run / "checkpoints"
    for e in (1, 2):  # two kept epochs with equal weights: a tie, which the rule gives to the later epoch
        shutil.copy(ckpts / "last.pt", ckpts / f"epoch_{e:03d}.pt")
    res = CliRunner().invoke(main, ["eval", "--checkpoint", str(second_run), "--select", "best-of", "--episodes", "1",
                                    "--max-steps", "10", "--conditions", "default", "--device", "cpu", "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.output[res.output.index("{"):])
    sel = report["selection"]
    assert [c["checkpoint"].rsplit("/", 1)[1] for c in sel["candidates"]] == ["epoch_001.pt", "epoch_002.pt"]
    assert sel["selected"].endswith("epoch_002.pt") and "Default" in sel["rule"]
    res = CliRunner().invoke(main, ["eval", "--checkpoint", str(second_run), "--select", "epoch:7", "--device", "cpu"])
    assert res.exit_code == 1 and "no checkpoint epoch_007.pt" in res.output and "epoch_001.pt" in res.output


@pytest.mark.slow
def test_compare_writes_table_one_with_expert_and_two_checkpoints(run_dir, second_run, tmp_path, monkeypatch):
    out = tmp_path / "table"
    # 60 steps: the scripted expert lifts within 43 (seed 0) and 49 (seed 1); the checkpoints fail and use all 60.
    res = CliRunner().invoke(main, ["eval", "--compare", str(run_dir / "run"), str(second_run), "--expert",
                                    "--task", "Lift", "--seeds", "0,1", "--episodes", "1", "--max-steps", "60",
                                    "--size", "32x32", "--rays", "observed,training", "--workers", "2",
                                    "--device", "cpu", "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads((out / "table.json").read_text())
    assert report["runs"] == ["run", "run_rgb", "expert"] and report["seeds"] == [0, 1]
    for run in report["runs"]:
        for row in ("Lift", "average"):
            cells = report["table"][run][row]
            assert {"default", "variant", "drop"} <= set(cells)
            assert len(cells["default"]["per_seed"]) == 2 and cells["default"]["episodes"] == 2
            assert cells["default"]["std"] == pytest.approx(np.std(cells["default"]["per_seed"], ddof=1))
    expert = report["table"]["expert"]["Lift"]
    assert expert["default"]["mean"] == expert["variant"]["mean"] == 1.0 and expert["drop"]["mean"] == 0.0
    assert "variant_training_rays" not in expert  # the expert sees no rays
    assert "variant_training_rays" in report["table"]["run"]["Lift"]
    table = (out / "table.md").read_text()
    assert "| Lift | expert | 100.0 ± 0.0 [0.0] | 100.0 ± 0.0 [0.0] | 0.0 ± 0.0 [0.0] | n/a | n/a |" in table
    assert table.count("**Average**") == 3
    assert (out / "table.png").stat().st_size > 10_000
    # Rerun: every job's result is kept under out/jobs, so nothing rolls out again and the table is the same.
    import raydata.eval_compare as ec

    def no_rollouts(jobs, *a, **k):
        assert not jobs, f"{len(jobs)} jobs ran again"
        return []

    monkeypatch.setattr(ec, "run_jobs", no_rollouts)
    res = CliRunner().invoke(main, ["eval", "--compare", str(run_dir / "run"), str(second_run), "--expert",
                                    "--task", "Lift", "--seeds", "0,1", "--episodes", "1", "--max-steps", "60",
                                    "--size", "32x32", "--rays", "observed,training", "--workers", "2",
                                    "--device", "cpu", "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    assert (out / "table.md").read_text() == table


@pytest.mark.parametrize("args, code, message", [
    (["--compare", "--out", "t"], 2, "needs run folders"),
    (["--compare", "--expert"], 2, "needs --out"),
    (["somewhere", "--expert"], 2, "go with --compare"),
    (["--expert", "--task", "Lift,Stack"], 2, "one task without --compare"),
    (["--compare", "--expert", "--rays", "sideways", "--out", "t"], 1,
     "--rays ['sideways']: choose from observed, training, wrist-shuffle, training-pose"),
    (["--compare", "nope", "--out", "t"], 1, "not found"),
    (["--checkpoint", "nope", "--select", "worst"], 1, "choose last, best-of or epoch:N"),
])
def test_compare_and_select_bad_input_is_one_clear_line(tmp_path, monkeypatch, args, code, message):
    monkeypatch.chdir(tmp_path)
    if "--select" in args:
        (tmp_path / "nope").mkdir()
        (tmp_path / "nope" / "last.pt").write_bytes(b"")  # never loaded: the selection is refused first
    res = CliRunner().invoke(main, ["eval", *args])
    assert res.exit_code == code, res.output
    assert message in res.output and "Traceback" not in res.output
