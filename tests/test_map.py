"""Saved maps: round trip, refusals (corrupt, version, calibration, vocabulary, other room), relocalisation.

Three short synthetic sessions are rendered once for the module: A and B fly different paths
(trajectory seeds 0 and 21, B starting about 1.2 m further along A's path) through the same room
(scene seed 2001), C flies through another room (scene seed 2002). A is run once; its ``map/``
is what the other tests load.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from vio.cli import main
from vio.datasets.euroc import open_euroc
from vio.datasets.synthetic import SynthConfig, generate
from vio.datasets.trajectory_io import read_tum
from vio.eval.config import Alignment, EvalConfig
from vio.eval.evaluate import alignment_of, evaluate
from vio.mapstore import EDGE_MAP_LOOP, EDGE_ODOMETRY, MapError, VioMap, build_arrays, load_map, merge, save_map
from vio.maprun import MapOptions, NotLocalisedError
from vio.runner import run_dataset
from vio.types import RectifiedStereoCamera

pytestmark = pytest.mark.slow  # renders sequences and runs the pipeline (CI runs it; -m "not slow" skips)

SE3 = EvalConfig(align=Alignment.SE3, rpe=(), segments_m=())


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("map_sessions")
    out = {}
    for name, seconds, seed, scene in (("A", 6.0, 0, 2001), ("B", 5.0, 21, 2001), ("C", 4.0, 3, 2002)):
        out[name] = generate(root / name, SynthConfig(seconds=seconds, seed=seed, scene_seed=scene))
    out["runA"] = run_dataset(out["A"], root / "runA", show_progress=False)
    out["runB"] = run_dataset(out["B"], root / "runB", show_progress=False,
                              map_options=MapOptions(out["runA"], update=True))
    return out


def _gt(ds: Path):
    return open_euroc(ds).ground_truth


# ----------------------------------------------------------------------------- format


def _tiny_map(k: int = 3, seed: int = 0) -> VioMap:
    rng = np.random.default_rng(seed)
    cam = RectifiedStereoCamera(400.0, 400.0, 320.0, 240.0, 0.1, np.eye(4), 640, 480)
    feats = []
    for i in range(k):
        n = 5 + i
        feats.append((rng.uniform(0, 600, (n, 2)), rng.integers(0, 256, (n, 32)), rng.normal(size=(n, 3)),
                      np.sort(rng.choice(1000, 4, replace=False)), rng.uniform(size=4)))
    T = np.repeat(np.eye(4)[None], k, axis=0)
    T[:, 0, 3] = np.arange(k)
    edges = [(i, i + 1, np.eye(4), np.eye(6) * 1e-4, EDGE_ODOMETRY, True) for i in range(k - 1)]
    return VioMap(cam, "ab" * 32, build_arrays(np.arange(k, dtype=np.int64) * 10**9, np.zeros(k), T, feats, edges),
                  ({"dataset": "x"},))


def test_a_map_saves_and_loads_bit_for_bit_and_merges_with_offsets(tmp_path: Path) -> None:
    m = _tiny_map()
    back = load_map(save_map(tmp_path / "m", m))
    assert back.equals(m) and back.map_id == m.map_id
    other = _tiny_map(2, seed=1)
    assert not other.equals(m)
    merged = merge(m, other, [(2, 0, np.eye(4), np.eye(6), True)])
    assert merged.num_keyframes == 5 and len(merged.sessions) == 2
    np.testing.assert_array_equal(merged.features(3)[1], other.features(0)[1])
    assert merged.arrays["edge_ab"].tolist()[-1] == [2, 3]  # new keyframe 0 is merged keyframe 3
    assert merged.arrays["edge_kind"][-1] == EDGE_MAP_LOOP
    assert load_map(save_map(tmp_path / "merged", merged)).equals(merged)


def test_sessions_with_one_scene_seed_share_the_room_and_fly_other_paths(sessions: dict[str, Path]) -> None:
    info = {k: json.loads((sessions[k] / "synth.json").read_text()) for k in "ABC"}
    room = ("room_lo", "room_hi", "boxes", "markers_W", "scene_seed")
    assert all(info["A"][k] == info["B"][k] for k in room)
    assert info["A"]["boxes"] != info["C"]["boxes"] and info["A"]["scene_seed"] != info["C"]["scene_seed"]
    start_a, start_b = _gt(sessions["A"]).p_W_X[0], _gt(sessions["B"]).p_W_X[0]
    assert np.linalg.norm(start_a - start_b) > 0.5  # B starts elsewhere in the same world frame


def test_every_run_writes_its_map_with_the_keyframes_and_the_odometry_edges(sessions: dict[str, Path]) -> None:
    run = sessions["runA"]
    m = load_map(run)
    stats = json.loads((run / "stats.json").read_text())
    assert m.num_keyframes == stats["keyframes"] > 5
    assert int(np.sum(m.arrays["edge_kind"] == EDGE_ODOMETRY)) == m.num_keyframes - 1
    kf = read_tum(run / "keyframes.txt")
    np.testing.assert_array_equal(kf.t_ns, m.arrays["kf_t_ns"])
    np.testing.assert_allclose(kf.p_W_X, m.T_W_B[:, :3, 3], atol=1e-8)
    depth = np.isfinite(m.arrays["feat_p_Rl"][:, 2])
    assert depth.sum() > 50 * m.num_keyframes  # stereo landmarks with descriptors
    assert load_map(save_map(run.parent / "copy", m)).equals(m)


def _broken(tmp_path: Path, src: Path, how: str) -> Path:
    dst = tmp_path / "broken"
    shutil.copytree(src / "map", dst)
    head = yaml.safe_load((dst / "map.yaml").read_text())
    if how == "version":
        head["version"] = 99
    elif how == "calibration":
        head["camera"]["fx"] += 1.0
    elif how == "vocabulary":
        head["vocabulary_sha256"] = "0" * 64
    elif how == "other arrays":
        head["map_id"] = "f" * 32
    if how == "truncated":
        data = (dst / "map.npz").read_bytes()
        (dst / "map.npz").write_bytes(data[: len(data) // 2])
    else:
        (dst / "map.yaml").write_text(yaml.safe_dump(head))
    return dst


@pytest.mark.parametrize("how,words", [("truncated", "corrupt map arrays"), ("version", "version 99"),
                                       ("other arrays", "another map"), ("calibration", "another calibration"),
                                       ("vocabulary", "another vocabulary")])
def test_a_bad_map_is_refused_with_one_line_naming_the_file_and_exit_2(
        tmp_path: Path, sessions: dict[str, Path], capsys: pytest.CaptureFixture[str], how: str, words: str) -> None:
    bad = _broken(tmp_path, sessions["runA"], how)
    out = tmp_path / "run"
    code = main(["-q", "run", str(sessions["C"]), "--out", str(out), "--map", str(bad)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and not out.exists()
    assert len(err.splitlines()) == 1 and words in err and str(bad) in err, err
    if how in ("truncated", "version", "other arrays"):
        with pytest.raises(MapError):
            load_map(bad)


def test_a_missing_map_is_refused(tmp_path: Path, sessions: dict[str, Path]) -> None:
    with pytest.raises(MapError, match="no map here"):
        load_map(tmp_path)


# ----------------------------------------------------------------------------- localisation


def test_the_second_session_relocalises_at_once_and_lands_in_the_map_frame(sessions: dict[str, Path]) -> None:
    run_b = sessions["runB"]
    st = json.loads((run_b / "stats.json").read_text())
    m = st["map"]
    assert m["relocalised"] and m["matches_accepted"] >= 2 and m["map_keyframes_used"] >= 2
    # the first frame's query (during the 1 s static initialisation) starts the consistency chain, so
    # the first keyframe relocalises, and is applied at once: 1 s after the first frame
    assert m["first_frame_query"]["after_start_s"] == 0.0 and m["first_frame_query"]["verified"] is not None
    rel = m["relocalisation"]
    assert rel["keyframe"] == 0 and rel["after_first_keyframe_s"] == 0.0
    assert rel["after_start_s"] <= 1.0 and rel["applied_after_start_s"] <= 1.0
    # once in the map's frame, map reuse by projection anchors the keyframes to the map's
    assert st["loop"]["reuse"]["map_anchors"] >= 3
    al = alignment_of(_gt(sessions["A"]), read_tum(sessions["runA"] / "trajectory.txt"), SE3)
    gt_b = _gt(sessions["B"])
    # B's own odometry frame (first pose) is far from A's: the map is what brings it there
    far = evaluate(gt_b, read_tum(run_b / "trajectory_odom.txt"), SE3, alignment=al).ate_stats()["rmse"]
    near = evaluate(gt_b, read_tum(run_b / "trajectory.txt"), SE3, alignment=al).ate_stats()["rmse"]
    online = evaluate(gt_b, read_tum(run_b / "trajectory_online.txt"), SE3, alignment=al).ate_stats()["max"]
    assert far > 0.5 and near < 0.02 and online < 0.05, (far, near, online)  # online: in the map from its start


def test_a_session_started_in_flight_starts_in_the_map_frame_and_a_refused_start_falls_back(
        tmp_path: Path, sessions: dict[str, Path]) -> None:
    """B from 3 s (after its standstill and ramp: a moving start): two early frames posed in A's map give
    the estimator's first state in the map frame; refusing them gives the start without the map."""
    al = alignment_of(_gt(sessions["A"]), read_tum(sessions["runA"] / "trajectory.txt"), SE3)
    gt_b = _gt(sessions["B"])
    run = run_dataset(sessions["B"], tmp_path / "moving", start_s=3.0, show_progress=False,
                      map_options=MapOptions(sessions["runA"]))
    m = json.loads((run / "stats.json").read_text())["map"]
    rel, start = m["relocalisation"], m["start_in_map"]
    assert start["used"] and start["map_poses"] >= 2 and sum(q["verified"] is not None for q in m["early_queries"]) >= 2
    assert rel["how"] == "started in the map frame" and rel["keyframe"] == 0 and rel["after_start_s"] <= 1.0
    online = evaluate(gt_b, read_tum(run / "trajectory_online.txt"), SE3, alignment=al).ate_stats()
    assert online["max"] < 0.05 and read_tum(run / "trajectory_online.txt").t_ns[0] - m["early_queries"][0]["t_ns"] \
        <= 1_000_000_000  # the online output exists, in the map frame, within 1 s of the first frame
    strict = tmp_path / "strict.yaml"  # no disagreement tolerated: every start in the map is refused
    strict.write_text(yaml.safe_dump({"backend": {"moving_init": {"map_start": {"max_disagreement_m": 1e-9}}}}))
    run2 = run_dataset(sessions["B"], tmp_path / "refused", config_path=strict, start_s=3.0, show_progress=False,
                       map_options=MapOptions(sessions["runA"]))
    m2 = json.loads((run2 / "stats.json").read_text())["map"]
    assert not m2["start_in_map"]["used"] and "disagree" in m2["start_in_map"]["rejections"][0]
    assert m2["relocalised"] and m2["relocalisation"]["how"] == "map match"  # today's path: a keyframe's match
    assert m2["relocalisation"]["after_start_s"] > rel["after_start_s"]
    assert evaluate(gt_b, read_tum(run2 / "trajectory.txt"), SE3, alignment=al).ate_stats()["rmse"] < 0.02


def test_update_map_merges_the_new_keyframes_with_edges_to_the_map(sessions: dict[str, Path]) -> None:
    a, merged = load_map(sessions["runA"]), load_map(sessions["runB"])
    n_b = json.loads((sessions["runB"] / "stats.json").read_text())["keyframes"]
    assert merged.num_keyframes == a.num_keyframes + n_b and len(merged.sessions) == 2
    np.testing.assert_array_equal(merged.T_W_B[: a.num_keyframes], a.T_W_B)
    cross = merged.arrays["edge_ab"][merged.arrays["edge_kind"] == EDGE_MAP_LOOP]
    assert len(cross) >= 2 and np.all(cross[:, 0] < a.num_keyframes) and np.all(cross[:, 1] >= a.num_keyframes)
    assert merged.sessions[1]["dataset"] == str(sessions["B"].resolve())


def test_a_merged_map_localises_a_session_again(tmp_path: Path, sessions: dict[str, Path]) -> None:
    run = run_dataset(sessions["B"], tmp_path / "again", show_progress=False, map_options=MapOptions(sessions["runB"]))
    m = json.loads((run / "stats.json").read_text())["map"]
    assert m["relocalised"] and m["map_keyframes"] == load_map(sessions["runB"]).num_keyframes
    al = alignment_of(_gt(sessions["A"]), read_tum(sessions["runA"] / "trajectory.txt"), SE3)
    assert evaluate(_gt(sessions["B"]), read_tum(run / "trajectory.txt"), SE3, alignment=al).ate_stats()["rmse"] < 0.02


def test_a_map_of_another_room_is_never_accepted(tmp_path: Path, sessions: dict[str, Path],
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    run_c = run_dataset(sessions["C"], tmp_path / "runC", show_progress=False,
                        map_options=MapOptions(sessions["runA"]))
    m = json.loads((run_c / "stats.json").read_text())["map"]
    assert not m["relocalised"] and m["matches_accepted"] == 0
    assert m["recognition"]["queries_with_candidates"] > 0  # it did look: candidates were verified and rejected
    assert "never relocalised" in capsys.readouterr().out
    with pytest.raises(NotLocalisedError, match="never relocalised"):
        run_dataset(sessions["C"], tmp_path / "runC2", show_progress=False,
                    map_options=MapOptions(sessions["runA"], require=True))
    assert not (tmp_path / "runC2").exists()


def test_eval_align_from_applies_the_mapping_runs_alignment_and_fits_nothing(
        tmp_path: Path, sessions: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    args = ["-q", "eval", str(sessions["runB"]), "--align", "se3", "--no-plots"]
    assert main(args + ["--align-from", str(sessions["runA"]), "--out", str(tmp_path / "from_a")]) == 0
    assert main(args + ["--out", str(tmp_path / "fit")]) == 0
    capsys.readouterr()
    from_a = json.loads((tmp_path / "from_a" / "report.json").read_text())
    fit = json.loads((tmp_path / "fit" / "report.json").read_text())
    assert from_a["inputs"]["align_from"] == str(sessions["runA"])
    al = alignment_of(_gt(sessions["A"]), read_tum(sessions["runA"] / "trajectory.txt"), SE3)
    np.testing.assert_allclose(from_a["alignment"]["translation_m"], al.translation, atol=1e-12)
    assert not np.allclose(fit["alignment"]["translation_m"], al.translation, atol=1e-6)
    assert from_a["ate"]["rmse"] < 0.02
