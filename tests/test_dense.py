"""Dense mapping: SGBM depth against exact rendered depth, TSDF fusion of a box room, the array
(CuPy-code) TSDF against Open3D's, occupancy files read back, and the `vio map` command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vio.datasets.scene import Box, Scene
from vio.datasets.scene_mesh import box_room_mesh
from vio.types import CameraModel, RectifiedStereoCamera

pytestmark = pytest.mark.slow  # renders sequences and runs the pipeline (CI runs it; -m "not slow" skips)

pytest.importorskip("open3d")

W, H, F, B = 752, 480, 436.0, 0.11  # a rectified EuRoC-like stereo camera
ROOM_LO, ROOM_HI = (-2.0, -1.5, 0.0), (2.0, 1.5, 2.5)
BOXES = (Box((0.8, 0.4, 0.0), (1.5, 1.2, 0.9)),)
VOXEL = 0.05


def _T(yaw: float, p: tuple[float, float, float], pitch: float = 0.0) -> np.ndarray:
    """Camera -> world: optical axis (camera z) horizontal at heading ``yaw``, tilted down by ``pitch``."""
    fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, fwd], axis=1)
    T[:3, 3] = p
    return T


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene(ROOM_LO, ROOM_HI, BOXES, seed=3, texel_m=0.004, markers_per_wall=0)


@pytest.fixture(scope="module")
def pinhole() -> CameraModel:
    return CameraModel(W, H, F, F, (W - 1) / 2, (H - 1) / 2)


@pytest.fixture(scope="module")
def stereo_cam() -> RectifiedStereoCamera:
    return RectifiedStereoCamera(F, F, (W - 1) / 2, (H - 1) / 2, B, np.eye(4), W, H)


def _true_z(scene: Scene, cam: CameraModel, T_W_C: np.ndarray) -> np.ndarray:
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    ray = np.sqrt(((u - cam.cx) / cam.fx) ** 2 + ((v - cam.cy) / cam.fy) ** 2 + 1.0)
    return (scene.depth(T_W_C, cam) / ray).astype(np.float32)


POSES = [_T(y, (x, yy, 1.2), 0.25) for y, x, yy in ((0.0, -1.0, 0.0), (1.2, -0.5, -0.6), (2.5, 0.3, 0.2),
                                                    (-1.6, 0.0, 0.5), (3.6, 0.5, -0.3), (-0.6, -1.2, 0.6))]
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])


def test_sgbm_depth_of_a_rendered_pair_matches_the_exact_depth(scene, pinhole, stereo_cam) -> None:
    from vio.frontend.dense_depth import StereoDepth, StereoDepthConfig

    T = POSES[0]
    right = T @ np.array([[1, 0, 0, B], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    rng = np.random.default_rng(5)  # sensor noise: the smoothness terms matter once there is some
    left_img, right_img = (np.clip(scene.render_float(P, pinhole) + rng.normal(0, 2.0, (H, W)), 0, 255).astype(np.uint8)
                           for P in (T, right))
    truth = _true_z(scene, pinhole, T)
    sd = StereoDepth(stereo_cam, StereoDepthConfig(min_depth_m=0.4, max_depth_m=5.0))
    z = sd.depth(left_img, right_img)
    ok = z > 0
    assert ok.mean() > 0.8
    disp_err = np.abs(F * B / z[ok] - F * B / truth[ok])
    assert np.median(disp_err) < 0.25
    assert np.mean(disp_err > 1.0) < 0.05
    # the left/right order matters: swapped images match almost nothing consistently
    swapped = sd.depth(right_img, left_img)
    assert (swapped > 0).mean() < 0.5 * ok.mean()
    # the floor (slanted in the image's vertical direction) is unbiased only with the flipped pass
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    p_w = np.stack([(u - (W - 1) / 2) / F * truth, (v - (H - 1) / 2) / F * truth, truth], -1) @ T[:3, :3].T + T[:3, 3]
    floor = (p_w[..., 2] < 0.005) & (truth < 3.5)
    one_way = StereoDepth(stereo_cam, StereoDepthConfig(min_depth_m=0.4, max_depth_m=5.0, vertical_symmetric=False))
    bias = {}
    for name, est in (("symmetric", z), ("one_way", one_way.depth(left_img, right_img))):
        sel = floor & (est > 0)
        assert sel.sum() > 2000
        bias[name] = float(np.median(est[sel] - truth[sel]))
    assert abs(bias["one_way"]) > 2 * abs(bias["symmetric"])
    assert abs(bias["symmetric"]) < 0.01
    # the pixels dropped next to depth discontinuities are the badly matched ones (foreground fattening)
    keep_all = StereoDepth(stereo_cam, StereoDepthConfig(min_depth_m=0.4, max_depth_m=5.0, edge_max_range_px=0))
    z_all = keep_all.depth(left_img, right_img)
    dropped = (z_all > 0) & (z == 0)
    assert 0.002 < dropped.sum() / (z_all > 0).sum() < 0.1  # the filter took effect, on few pixels
    err = np.abs(z_all - truth)
    assert np.mean(err[dropped]) > 3 * np.mean(err[z > 0])


@pytest.fixture(scope="module")
def fused(scene, pinhole):
    """Exact depth images of the box room fused by Open3D and by the NumPy array kernels."""
    from vio.dense.kernels import free_space_hits, tsdf_update
    from vio.dense.tsdf_open3d import Open3DTSDF

    origin = np.array([-44, -34, -4])
    shape = (89, 69, 59)
    trunc = 4 * VOXEL
    o3 = Open3DTSDF(VOXEL, trunc, 4.0)
    tsdf, weight = np.ones(shape, np.float32), np.zeros(shape, np.float32)
    hits = np.zeros(shape, np.int32)
    for T in POSES:
        z = _true_z(scene, pinhole, T)
        o3.integrate(z, K, np.linalg.inv(T))
        tsdf_update(np, tsdf, weight, origin, VOXEL, z, K, np.linalg.inv(T), trunc, 4.0)
        free_space_hits(np, hits, origin, VOXEL, z, K, T, trunc, 4.0, 4)
    return o3, origin, shape, tsdf, weight, hits


def _true_triangles() -> np.ndarray:
    V, T = box_room_mesh(np.array(ROOM_LO), np.array(ROOM_HI), BOXES)
    return V[T]


def test_tsdf_of_exact_depth_reproduces_the_box_room(fused) -> None:
    from vio.eval.dense import point_triangle_distance

    o3, *_ = fused
    v, t = o3.mesh(1.0)
    assert len(t) > 1000
    d = point_triangle_distance(v, _true_triangles())
    assert d.mean() < 0.01 and np.percentile(d, 95) < 0.025


def test_the_array_tsdf_equals_open3d_where_both_observed(fused) -> None:
    from vio.dense.tsdf_open3d import mesh_from_dense

    o3, origin, shape, tsdf, weight, _ = fused
    t_o3, w_o3 = o3.to_dense(origin, shape)
    both = (w_o3 > 0) & (w_o3 == weight)
    assert both.sum() > 10000
    assert np.abs(t_o3[both] - tsdf[both]).max() < 1e-4
    # the surfaces: the array volume meshed by the same extractor lies within a tenth of a voxel
    va, _ = mesh_from_dense(tsdf, weight, origin, VOXEL, 1.0)
    vo, _ = o3.mesh(1.0)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(vo).query(va)
    assert np.percentile(d, 99) < 0.1 * VOXEL


def test_depth_weighted_fusion_agrees_between_open3d_and_the_array_kernel(scene, pinhole) -> None:
    """Near depths weigh twice: Open3D (near part integrated again) equals the kernel's weight-2 update."""
    from vio.dense.kernels import tsdf_update
    from vio.dense.tsdf_open3d import Open3DTSDF

    origin, shape, trunc, near = np.array([-44, -34, -4]), (89, 69, 59), 4 * VOXEL, 2.0
    o3 = Open3DTSDF(VOXEL, trunc, 4.0, near_depth_m=near, near_weight=2)
    tsdf, weight = np.ones(shape, np.float32), np.zeros(shape, np.float32)
    plain = np.zeros(shape, np.float32)
    for T in POSES[:3]:
        z = _true_z(scene, pinhole, T)
        o3.integrate(z, K, np.linalg.inv(T))
        tsdf_update(np, tsdf, weight, origin, VOXEL, z, K, np.linalg.inv(T), trunc, 4.0, near, 2.0)
        tsdf_update(np, np.ones(shape, np.float32), plain, origin, VOXEL, z, K, np.linalg.inv(T), trunc, 4.0)
    assert (weight > plain).sum() > 10000 and (weight[plain > 0] <= 2 * plain[plain > 0]).all()  # it took effect
    t_o3, w_o3 = o3.to_dense(origin, shape)
    both = (w_o3 > 0) & (w_o3 == weight)
    assert both.sum() > 10000 and np.abs(t_o3[both] - tsdf[both]).max() < 1e-4


def test_free_space_rays_clear_the_range_in_front_of_a_far_surface() -> None:
    """A surface beyond the free-space range clears the range; a near one clears up to the margin before it."""
    from vio.dense.kernels import free_space_hits

    Kc = np.array([[100.0, 0, 10], [0, 100.0, 10], [0, 0, 1]])
    origin, shape = np.array([-20, -20, -2]), (41, 41, 160)  # camera at the origin looking along +z
    reach = {}
    for z_surf in (8.0, 3.0):
        hits = np.zeros(shape, np.int32)
        free_space_hits(np, hits, origin, VOXEL, np.full((21, 21), z_surf, np.float32), Kc, np.eye(4), 0.2, 5.0, 1)
        axis = hits[20, 20]  # the voxels on the optical axis, centre z = (k - 2) * VOXEL
        reach[z_surf] = (np.flatnonzero(axis).max() - 2) * VOXEL
    assert abs(reach[8.0] - 5.0) <= VOXEL and abs(reach[3.0] - 2.8) <= VOXEL


def test_dense_export_of_open3d_meshes_identically(fused) -> None:
    from vio.dense.tsdf_open3d import mesh_from_dense

    o3, origin, shape, *_ = fused
    t, w = o3.to_dense(origin, shape)
    v1, f1 = o3.mesh(1.0)
    v2, f2 = mesh_from_dense(t, w, origin, VOXEL, 1.0)
    assert len(f1) == len(f2) and len(v1) == len(v2)
    assert np.allclose(np.sort(v1, axis=0), np.sort(v2, axis=0), atol=1e-6)


def test_occupancy_grid_matches_the_room_and_reads_back(fused, tmp_path: Path) -> None:
    from vio.dense.occupancy import classify, project_band, read_map_server, write_map_server

    o3, origin, shape, tsdf, weight, hits = fused
    g3 = classify(tsdf, weight, hits, origin, VOXEL, 1.0, 1)
    g2 = project_band(g3, 0.0, 0.2, 1.8)
    ix = lambda x: int(round(x / VOXEL)) - origin[0]  # noqa: E731
    iy = lambda y: int(round(y / VOXEL)) - origin[1]  # noqa: E731
    assert g2.labels[ix(-2.0), iy(0.0)] == 1  # the wall at x = -2
    assert g2.labels[ix(-0.5), iy(0.0)] == 0  # open floor
    assert g2.labels[ix(0.8), iy(0.8)] == 1  # the box side at x = 0.8
    assert g2.labels[ix(-2.15), iy(0.0)] == -1  # behind the wall
    write_map_server(tmp_path, g2, 0.65, 0.196)
    text = (tmp_path / "map.yaml").read_text()
    assert "mode: trinary" in text and "image: map.pgm" in text and "negate: 0" in text
    back = read_map_server(tmp_path / "map.yaml")
    assert np.array_equal(back.labels, g2.labels)
    assert np.allclose(back.origin_xy_m, g2.origin_xy_m) and back.resolution_m == pytest.approx(VOXEL)
    raw = (tmp_path / "map.pgm").read_bytes()
    assert raw.startswith(b"P5") and raw.count(bytes([205])) > 0  # unknown cells exist


def test_occupied_voxels_hold_the_surface_even_where_the_tsdf_overstates_the_distance() -> None:
    """A horizontal surface seen at a grazing angle: the projective TSDF overstates the distance to it 4 times,
    so no voxel centre has |sdf| <= voxel / 2; the voxel the zero crossing passes through is still occupied."""
    from vio.dense.occupancy import OCCUPIED, FREE, UNKNOWN, classify

    shape, trunc, z_top = (6, 6, 40), 4 * VOXEL, 0.9 + 0.01  # voxel layer k has its centre at z = k * VOXEL
    z = np.arange(shape[2]) * VOXEL
    tsdf = np.clip(4.0 * (z - z_top) / trunc, -1.0, 1.0).astype(np.float32) * np.ones(shape, np.float32)
    weight = np.full(shape, 3.0, np.float32)
    hits = np.zeros(shape, np.int32)
    k_top = int(round(z_top / VOXEL))  # layer 18, centre 0.90 m, 1 cm below the surface
    assert np.abs(tsdf[0, 0, k_top]) * trunc > 0.5 * VOXEL  # the old |sdf| test would find no surface voxel
    lab = classify(tsdf, weight, hits, np.zeros(3, np.int64), VOXEL, 3.0, 2).labels
    assert (lab[:, :, k_top] == OCCUPIED).all()
    assert (lab[:, :, k_top + 1:] == FREE).all() and (lab[:, :, :k_top] == UNKNOWN).all()
    # weights below occupied_min_weight: no surface, nothing in front counts as seen
    lab_low = classify(tsdf, np.full(shape, 2.0, np.float32), hits, np.zeros(3, np.int64), VOXEL, 3.0, 2).labels
    assert (lab_low == UNKNOWN).all()


def test_the_body_path_clears_its_footprint() -> None:
    from vio.dense.occupancy import FREE, OCCUPIED, classify, footprint_mask

    origin, shape = np.array([-10, -10, 0]), (41, 21, 41)
    path = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]])  # a 1 m straight flight at 1 m height
    mask = footprint_mask(path, origin, shape, VOXEL, 0.3)
    at = lambda x, y, zz: tuple(int(round(c / VOXEL)) - o for c, o in zip((x, y, zz), origin))  # noqa: E731
    assert mask[at(0.5, 0.25, 1.0)] and mask[at(0.5, 0.0, 1.3)] and mask[at(1.2, 0.0, 1.0)]
    assert not mask[at(0.5, 0.35, 1.0)] and not mask[at(1.35, 0.0, 1.0)] and not mask[at(0.5, 0.0, 0.65)]
    tsdf = np.ones(shape, np.float32)
    tsdf[:, :, int(round(1.0 / VOXEL)) - origin[2]:] = -1.0  # a (wrong) surface at the flight height
    lab = classify(tsdf, np.full(shape, 3.0, np.float32), np.zeros(shape, np.int32), origin, VOXEL, 3.0, 2,
                   footprint=mask).labels
    assert (lab[mask] == FREE).all() and (lab[~mask] == OCCUPIED).any()  # the surface stays outside the path
    assert not footprint_mask(path, origin, shape, VOXEL, 0.0).any()
    # a jump longer than max_step_m (a reset of the estimate) clears only its end points
    jump = footprint_mask(path, origin, shape, VOXEL, 0.3, max_step_m=0.5)
    assert jump[at(0.0, 0.0, 1.0)] and jump[at(1.0, 0.0, 1.0)] and not jump[at(0.5, 0.0, 1.0)]


def test_the_true_floor_plan_and_distances_of_eval() -> None:
    from vio.eval.dense import floor_plan, point_triangle_distance

    tri = _true_triangles()
    d = point_triangle_distance(np.array([[0.0, 0.0, 1.0], [-2.5, 0.0, 1.0], [1.0, 0.8, 1.0]]), tri)
    assert np.allclose(d, [0.9, 0.5, 0.1])  # to the box corner, from behind the wall, above the box top
    lab = floor_plan(np.array(ROOM_LO), np.array(ROOM_HI), [(np.array(b.lo), np.array(b.hi)) for b in BOXES],
                     np.array([-2.5, -2.0]), VOXEL, (101, 81), (0.2, 1.8))
    assert lab[10, 40] == 1 and lab[50, 40] == 0 and lab[0, 0] == -1  # wall x=-2, centre, outside


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A 1.2 s synthetic sequence and a run folder holding its ground-truth keyframes."""
    from vio.datasets.synthetic import SynthConfig, generate
    from vio.datasets.euroc import open_euroc
    from vio.datasets.trajectory_io import write_tum
    from vio.trajectory import interpolate

    root = tmp_path_factory.mktemp("dense")
    ds = generate(root / "synth", SynthConfig(seconds=1.2, seed=6, static_start_s=0.5))
    seq = open_euroc(ds)
    t = seq.frame_t_ns[::4]
    run = root / "run"
    run.mkdir()
    write_tum(run / "keyframes.txt", interpolate(seq.ground_truth, t), header="ground-truth keyframes")
    (run / "stats.json").write_text(json.dumps({"dataset": str(ds)}))
    return run


def test_vio_map_writes_every_product(tiny_run: Path) -> None:
    from vio.cli import main
    from vio.dense.occupancy import read_map_server

    synth = Path(json.loads((tiny_run / "stats.json").read_text())["dataset"])
    assert (synth / "scene_mesh.ply").read_text().startswith("ply\nformat ascii 1.0")
    assert main(["-q", "map", str(tiny_run), "--voxel", "0.1"]) == 0
    out = tiny_run / "dense"
    for name in ("mesh.ply", "points.ply", "map.pgm", "map.yaml", "occupancy.npz", "occupancy.png", "dense.json"):
        assert (out / name).is_file(), name
    occ = np.load(out / "occupancy.npz")
    assert occ["labels"].dtype == np.int8 and set(np.unique(occ["labels"])) <= {-1, 0, 1}
    assert (occ["labels"] == 1).any() and (occ["labels"] == 0).any()
    assert read_map_server(out / "map.yaml").labels.shape == occ["labels"].shape[:2]
    stats = json.loads((out / "dense.json").read_text())
    assert stats["keyframes_fused"] == 6 and stats["mesh_vertices"] > 0


@pytest.mark.parametrize("argv, needle", [
    (["map", "{empty}"], "keyframes.txt: not found"),
    (["map", "{run}", "--voxel", "0"], "--voxel: must be > 0"),
    (["map", "{run}", "--voxel", "-0.05"], "--voxel: must be > 0"),
])
def test_bad_input_gives_one_line_and_exit_2(argv, needle, tiny_run: Path, tmp_path: Path, capsys) -> None:
    from vio.cli import main

    (tmp_path / "empty").mkdir()
    args = [a.format(empty=tmp_path / "empty", run=tiny_run) for a in argv]
    assert main(["-q", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1


def test_vio_run_dense_writes_the_dense_map_and_the_report_shows_its_occupancy_grid(synth_short: Path, tmp_path: Path) -> None:
    from vio.cli import main

    cfg = tmp_path / "coarse.yaml"
    cfg.write_text("dense: {voxel_m: 0.1}\n")
    out = tmp_path / "run"
    assert main(["-q", "run", str(synth_short), "--out", str(out), "--seconds", "2.5", "--no-loop-closure",
                 "--dense", "--config", str(cfg)]) == 0
    stats = json.loads((out / "dense" / "dense.json").read_text())
    assert stats["voxel_m"] == 0.1 and stats["keyframes_fused"] >= 2 and stats["mesh_vertices"] > 0
    assert main(["-q", "eval", str(out)]) == 0
    html = (out / "eval" / "report.html").read_text()
    assert "Occupancy grid of the dense map" in html and (out / "eval" / "plots" / "occupancy.png").is_file()
