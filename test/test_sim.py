"""LiDAR simulator: sensor geometry, exactness of the culled ray casting, ground truth, outputs, realism vs KITTI."""
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from rdmnet_core import cli
from rdmnet_core.sim.sequence import SimulationRequest, build_simulator
from rdmnet_core.geometry import inverse, relative_errors, transform_points
from rdmnet_core.sim.compare import RANGE_BINS, estimate_rings, scan_stats
from rdmnet_core.sim.ground import Ground
from rdmnet_core.sim.primitives import BUILDING, GROUND, PrimitiveBuilder
from rdmnet_core.sim.scene import Scene, build_path
from rdmnet_core.sim.sensors import SENSORS, get_sensor
from rdmnet_core.sim.simulator import Simulator
from rdmnet_core.sim.trajectory import KITTI_TR, Trajectory, TrajectoryError, load_kitti_gt, make_trajectory


def _request(scans, **kw):
    base = dict(sensor="hdl64", trajectory="kitti-09", start_index=10, stride=1, seed=0)
    base.update(kw)
    return SimulationRequest(scans=scans, **base)


def _ideal(sensor):
    """The sensor without noise, bias, dropout or weak-return loss: geometry only."""
    return replace(sensor, range_noise_std=0.0, range_bias_std=0.0, dropout=0.0, detect_threshold=1e-9)


def _flat_scene(wall_x=None):
    """Flat road at z = -1.73 under a straight path along x, optionally a wall facing the sensor at x = wall_x."""
    pos = np.column_stack([np.linspace(0, 100, 101), np.zeros(101), np.zeros(101)])
    path = build_path(pos, 1.73, 150.0, seed=0)
    ground = Ground(path, seed=0, terrain_amplitude=0.0, roughness=0.0, crown=0.0, offroad_roughness=0.0)
    b = PrimitiveBuilder()
    if wall_x is not None:
        b.box((wall_x + 0.5, 0.0, 5.0), (0.5, 30.0, 8.0), 0.0, 0.4, BUILDING)
    boxes, cyl, ell = b.build()
    return Scene(path, ground, boxes, cyl, ell, 0)


def _static(n=3):
    return Trajectory(np.arange(n) * 0.1, np.tile(np.eye(4), (n, 1, 1)), "static")


# -- sensor models -------------------------------------------------------------------------------------------------
def test_sensor_presets_match_datasheets():
    hdl = get_sensor("hdl64")
    el = np.asarray(hdl.elevations_deg)
    assert hdl.num_beams == 64 and el[0] == pytest.approx(2.0) and el[-1] == pytest.approx(-24.8)
    assert np.degrees(hdl.azimuth_step) == pytest.approx(0.1728, abs=2e-3) and hdl.max_range == 120.0
    assert 125_000 < hdl.num_rays < 140_000
    vlp = get_sensor("vlp16")
    assert vlp.num_beams == 16 and np.allclose(np.diff(vlp.elevations_deg), -2.0)
    os1 = get_sensor("os1-64")
    assert os1.num_beams == 64 and os1.elevations_deg[0] == pytest.approx(16.6)
    for s in SENSORS.values():
        d = s.directions()
        assert np.allclose(np.linalg.norm(d, axis=-1), 1.0)
        assert np.allclose(np.degrees(np.arcsin(d[:, 0, 2])), s.elevations_deg)
        t = s.column_times()
        assert np.all(np.diff(t) > 0) and -s.period / 2 <= t[0] and t[-1] < s.period / 2
        assert np.all(np.diff(s.azimuths()) < 0)  # clockwise spin
    with pytest.raises(ValueError):
        get_sensor("hdl32")


# -- geometry against the sensor model ----------------------------------------------------------------------------
def test_flat_ground_and_wall_points_follow_the_beam_model():
    sensor = _ideal(get_sensor("hdl64").reduced(2, 4))
    sim = Simulator(_static(), sensor, scene=_flat_scene(wall_x=20.0))
    s = sim.scan_at(0.0, 0)
    pts, ring = s.scan.points.astype(np.float64), s.scan.ring.astype(int)
    z_beam = pts[:, 2] - sensor.z_offsets()[ring]  # relative to each beam's own origin
    el = np.arctan2(z_beam, np.hypot(pts[:, 0], pts[:, 1]))
    assert np.abs(el - sensor.elevations()[ring]).max() < 1e-5  # every point lies on its beam
    ground = s.label == GROUND
    wall = s.label == BUILDING
    assert ground.sum() > 1000 and wall.sum() > 1000 and set(np.unique(s.label)) <= {GROUND, BUILDING}
    assert np.abs(pts[ground, 2] + 1.73).max() < 1e-4
    assert np.abs(pts[wall, 0] - 20.0).max() < 1e-4
    # Range of ground returns: (1.73 + beam offset) / sin(-elevation); beams above the horizon never hit it.
    r = np.linalg.norm(pts[ground] - np.column_stack([0 * ring[ground], 0 * ring[ground],
                                                     sensor.z_offsets()[ring[ground]]]), axis=1)
    expect = (1.73 + sensor.z_offsets()[ring[ground]]) / np.sin(-sensor.elevations()[ring[ground]])
    assert np.abs(r - expect).max() < 1e-4
    assert np.all(sensor.elevations()[ring[ground]] < 0)
    # The wall (x = 20, |y| < 30) shadows the ground behind it; nothing comes back past max range.
    g = pts[ground]
    behind = g[:, 0] > 20.0
    assert behind.sum() > 100 and np.all(np.abs(g[behind, 1]) / g[behind, 0] > 30.0 / 20.0 - 1e-3)
    assert np.linalg.norm(pts, axis=1).max() <= sensor.max_range


def test_range_noise_matches_the_sensor_model():
    sensor = replace(get_sensor("hdl64").reduced(2, 2), dropout=0.0, detect_threshold=1e-9)
    sim = Simulator(_static(), sensor, scene=_flat_scene())
    s = sim.scan_at(0.0, 0)
    pts, ring = s.scan.points.astype(np.float64), s.scan.ring.astype(int)
    z0 = sensor.z_offsets()[ring]
    r = np.linalg.norm(pts - np.column_stack([0 * z0, 0 * z0, z0]), axis=1)
    expect = (1.73 + z0) / np.sin(-sensor.elevations()[ring])
    err = r - expect
    assert abs(err.mean()) < 0.003 and err.std() == pytest.approx(sensor.range_noise_std, rel=0.1)


def test_culled_casting_equals_brute_force():
    """Angular culling must never lose a hit: same ranges and labels as testing every (primitive, ray) pair."""
    from rdmnet_core.sim.raycast import RayCaster

    sim, idx = build_simulator(_request(3, trajectory="kitti-00", start_index=120))
    sim.sensor = get_sensor("hdl64").reduced(4, 16)
    sim.caster = RayCaster(sim.scene, sim.sensor)
    for distortion in (False, True):
        sim.motion_distortion = distortion
        poses = sim.sweep_poses(float(sim.trajectory.times[idx[1]]))
        a = sim.caster.cast(poses[:, :3, 3], poses[:, :3, :3], np.random.default_rng(1))
        b = sim.caster.cast(poses[:, :3, 3], poses[:, :3, :3], np.random.default_rng(1), brute_force=True)
        assert b.num_pairs > 20 * a.num_pairs  # the culling does prune
        assert np.array_equal(np.isfinite(a.t), np.isfinite(b.t))
        assert np.array_equal(a.t, b.t) and np.array_equal(a.label, b.label)
        assert np.isfinite(a.t).mean() > 0.8


# -- ground truth ---------------------------------------------------------------------------------------------------
def test_kitti_gt_conversion_matches_the_real_folder(kitti09, shared_data):
    """13-column GT file -> LiDAR poses equals the official per-frame poses.txt of the real KITTI 09 frames."""
    traj = load_kitti_gt(shared_data / "kitti_odometry_gt_poses" / "09.txt")
    P = np.loadtxt(kitti09 / "poses.txt").reshape(-1, 3, 4)
    P = np.concatenate([P, np.tile([[[0, 0, 0, 1.0]]], (len(P), 1, 1))], axis=1)
    for i in range(1, len(P)):
        rel_real = inverse(KITTI_TR) @ inverse(P[0]) @ P[i] @ KITTI_TR
        rel_sim = inverse(traj.poses[10]) @ traj.poses[10 + i]
        assert np.abs(rel_sim - rel_real).max() < 2e-5  # both files carry 7 significant digits
    times = np.loadtxt(kitti09 / "times.txt")
    assert np.allclose(traj.times[10:15], times, atol=1e-5)


def _point_to_plane(ref, src_in_ref):
    tree = cKDTree(ref)
    d, nn = tree.query(src_in_ref, k=10, distance_upper_bound=1.0)
    ok = np.isfinite(d).all(1)
    nb = ref[nn[ok]]
    c = nb.mean(1)
    _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", nb - c[:, None], nb - c[:, None]))
    return np.abs(((src_in_ref[ok] - c) * vec[:, :, 0]).sum(1))


def test_ground_truth_aligns_consecutive_scans_to_noise_level():
    import small_gicp

    sim, idx = build_simulator(_request(2, stride=5))  # full HDL-64E, ~2 m apart on KITTI 09
    a, b = list(sim.run(idx))
    T_ab = inverse(a.pose) @ b.pose
    assert np.linalg.norm(T_ab[:3, 3]) > 1.0
    res = _point_to_plane(a.scan.points.astype(np.float64), transform_points(T_ab, b.scan.points.astype(np.float64)))
    assert np.median(res) < 0.03  # 2 cm range noise, 1.5 cm road roughness, vegetation scatter
    shifted = T_ab.copy()
    shifted[1:3, 3] += 0.1  # across the street and up: along-street shifts are what corridors hide
    res_bad = _point_to_plane(a.scan.points.astype(np.float64),
                              transform_points(shifted, b.scan.points.astype(np.float64)))
    assert np.median(res_bad) > 2 * np.median(res)
    # GICP started at the ground truth stays there.
    ref, ref_tree = small_gicp.preprocess_points(a.scan.points.astype(np.float64), downsampling_resolution=0.3)
    src, _ = small_gicp.preprocess_points(b.scan.points.astype(np.float64), downsampling_resolution=0.3)
    result = small_gicp.align(ref, src, ref_tree, init_T_target_source=T_ab, registration_type="GICP",
                              max_correspondence_distance=1.0)
    rre, rte = relative_errors(np.asarray(result.T_target_source), T_ab)
    assert rte < 0.03 and rre < 0.1


def test_motion_distortion_times_and_deskew():
    """Turning at 10 m/s and 1 rad/s inside a 40 m x 40 m walled yard, noise-free: per-point times are the firing
    times, and deskewing with the ground truth puts every wall point back on its wall plane."""
    b = PrimitiveBuilder()
    for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        b.box((20.5 * sx, 20.5 * sy, 5.0), (0.5 if sx else 21.0, 0.5 if sy else 21.0, 8.0), 0.0, 0.4, BUILDING)
    boxes, cyl, ell = b.build()
    yard = _flat_scene()
    yard = Scene(yard.path, yard.ground, boxes, cyl, ell, 0)
    t = np.array([0.0, 0.1, 0.2])
    poses = np.tile(np.eye(4), (3, 1, 1))
    for k, tk in enumerate(t - 0.1):
        c, s_ = np.cos(tk), np.sin(tk)
        poses[k, :2, :2] = [[c, -s_], [s_, c]]
        poses[k, 0, 3] = 10.0 * tk
    traj = Trajectory(t, poses, "turn")
    sensor = _ideal(get_sensor("hdl64").reduced(2, 2))
    scan = Simulator(traj, sensor, scene=yard, motion_distortion=True).scan_at(0.1, 0)
    tau = scan.scan.time
    assert tau.min() >= -sensor.period / 2 and tau.max() < sensor.period / 2
    for ring in range(sensor.num_beams):  # firing order within each ring
        assert np.all(np.diff(tau[scan.scan.ring == ring]) > 0)
    wall = scan.label == BUILDING
    assert wall.sum() > 5000
    pts = scan.scan.points.astype(np.float64)

    def off_wall(world):
        return np.minimum(np.abs(np.abs(world[:, 0]) - 20.0), np.abs(np.abs(world[:, 1]) - 20.0))

    raw = off_wall(transform_points(scan.pose, pts[wall]))  # as if the whole sweep came from the stamp pose
    T = traj.interpolate(0.1 + tau[wall])
    deskewed = off_wall(np.einsum("nij,nj->ni", T[:, :3, :3], pts[wall]) + T[:, :3, 3])
    assert deskewed.max() < 1e-3
    assert np.percentile(raw, 75) > 0.1  # up to 0.5 m of travel and 0.05 rad of turn either side of the stamp


def test_driven_corridor_is_free_of_obstacles():
    """No box, pole, trunk or low crown within 1.3 m of the driven path on a KITTI street grid with revisits."""
    from rdmnet_core.sim.scene import _footprint_samples, generate_scene

    traj = make_trajectory("kitti-00", 0)
    scene = generate_scene(traj.poses[:1500, :3, 3], 2)
    path, b, c, e = scene.path, scene.boxes, scene.cylinders, scene.ellipsoids
    assert len(b.yaw) > 1000 and len(c.z0) > 50 and len(e.center) > 50 and path.revisit.any()
    owner, pts = _footprint_samples(b.center[:, :2], b.half[:, :2], b.yaw, spacing=0.5)
    j, lat, _ = path.lateral(pts)
    low = b.center[owner, 2] - b.half[owner, 2] - path.z_road[j] < 4.0
    assert not np.any(low & (np.abs(lat) < 1.3))
    _, lat_c, _ = path.lateral(c.center)
    assert np.all(np.abs(lat_c) - c.radius >= 1.3)
    j, lat_e, _ = path.lateral(e.center[:, :2])
    under = e.center[:, 2] - e.radii[:, 2] - path.z_road[j]
    assert not np.any((np.abs(lat_e) - e.radii[:, :2].max(1) < 1.3) & (under < 4.0))


def test_moving_cars_move_between_scans():
    from rdmnet_core.sim.primitives import MOVING_CAR

    sim, idx = build_simulator(_request(2, trajectory="straight", start_index=0, stride=10, moving_cars_per_km=60.0,
                                        seed=3, sensor="vlp16"))
    movers = sim.scene.movers
    assert len(movers.s0) > 5 and np.all(movers.speed < 0)
    path = sim.scene.path
    for t in (0.0, 1.0):
        boxes = sim.scene.at_time(t).boxes
        moving = boxes.label == MOVING_CAR
        assert len(sim.scene.boxes.yaw) == (~moving).sum()  # the static world is untouched
        body = boxes.center[moving][: moving.sum() // 2]  # bodies first, then cabins
        j, lat, along = path.lateral(body[:, :2])
        expect = movers.s0 + movers.speed * t
        expect = np.sort(expect[(expect > path.s[0]) & (expect < path.s[-1])])
        assert len(expect) > 3
        assert np.allclose(np.sort(path.s[j] + along), expect, atol=0.02)
        assert np.all(lat > 2.0)  # oncoming lane, left of ours
    scans = list(sim.run(idx))
    assert sum((s.label == MOVING_CAR).sum() for s in scans) > 0


# -- determinism, outputs, CLI ------------------------------------------------------------------------------------
def test_same_seed_same_scans_other_seed_other_scene():
    sensor = get_sensor("os1-64").reduced(2, 2)
    runs = []
    for seed in (4, 4, 5):
        sim = Simulator(make_trajectory("loop", 40, seed=seed), sensor, seed=seed, scene_span=(0, 39))
        runs.append(sim.scan_at(0.3, 3))
    assert np.array_equal(runs[0].scan.points, runs[1].scan.points)
    assert np.array_equal(runs[0].scan.intensity, runs[1].scan.intensity)
    assert len(runs[0].scan) != len(runs[2].scan) or not np.array_equal(runs[0].scan.points, runs[2].scan.points)


def test_world_does_not_depend_on_the_simulated_span():
    """Same seed: a short run from frame 40 and a long run from frame 0 see the very same scan at frame 40."""
    short, i_short = build_simulator(_request(1, sensor="vlp16", start_index=40, trajectory="kitti-07"))
    long, i_long = build_simulator(_request(4, sensor="vlp16", start_index=0, stride=20, trajectory="kitti-07"))
    assert i_short[0] == i_long[2] == 40
    a = short.scan_at(float(short.trajectory.times[40]))
    b = long.scan_at(float(long.trajectory.times[40]))
    assert np.array_equal(a.pose, b.pose)
    assert np.array_equal(a.scan.points, b.scan.points) and np.array_equal(a.label, b.label)


def test_cli_writes_kitti_layout_and_bag(tmp_path):
    from rdmnet_core.sources import open_source
    from rdmnet_core.sources.kitti import KittiSource

    out = tmp_path / "seq"
    rc = cli.main(["simulate", "--output", str(out), "--scans", "3", "--sensor", "vlp16", "--trajectory",
                   "straight", "--seed", "1", "--stride", "2", "--motion-distortion", "--no-progress"])
    assert rc == 0
    bins = sorted((out / "velodyne").glob("*.bin"))
    assert [p.name for p in bins] == ["000000.bin", "000001.bin", "000002.bin"]
    kitti = KittiSource(out)
    lidar = np.loadtxt(out / "poses_lidar.txt").reshape(-1, 3, 4)
    assert np.allclose(kitti.ground_truth.poses[:, :3, :4], lidar, atol=1e-9)
    assert np.allclose(lidar[1, :3, 3], [2.0, 0.0, 0.0], atol=0.05)  # 10 m/s, stride 2 = 0.2 s
    assert np.allclose(np.loadtxt(out / "times.txt"), [0.0, 0.2, 0.4], atol=1e-6)
    import yaml

    assert yaml.safe_load((out / "simulation.yaml").read_text())["max_grade"] == 0.15  # the default bound, recorded
    kscans = list(kitti)
    bag = open_source(out / "bag")
    bscans = list(bag)
    assert len(bscans) == 3 and bag.ground_truth is not None and len(bag.ground_truth) == 3
    assert np.allclose(bag.ground_truth.poses, kitti.ground_truth.poses, atol=1e-6)
    for k, b in zip(kscans, bscans):
        assert np.array_equal(k.points, b.points) and b.time is not None and b.ring is not None
        assert np.abs(b.time).max() <= 0.05
    # Existing output is refused unless --overwrite.
    assert cli.main(["simulate", "--output", str(out), "--scans", "1", "--sensor", "vlp16", "--trajectory",
                     "straight", "--no-progress"]) == 2


def test_sim_source_feeds_the_odometry_pipeline_with_exact_gt():
    from rdmnet_core.sim.source import SimSource

    sim, idx = build_simulator(_request(3, sensor="vlp16", stride=3))
    src = SimSource(sim, idx)
    scans = list(src)
    assert len(scans) == src.num_scans == 3
    assert [s.stamp_ns for s in scans] == list(src.ground_truth.stamps_ns)
    expect = inverse(sim.trajectory.poses[idx[0]]) @ sim.trajectory.poses[idx[2]]
    assert np.allclose(src.ground_truth.relative(0, 2), expect, atol=1e-12)
    assert np.linalg.norm(expect[:3, 3]) > 2.0


def test_bad_requests_fail_with_clear_errors(tmp_path):
    with pytest.raises(TrajectoryError, match="needs"):
        make_trajectory("straight", 5).subset(0, 10, 1)
    with pytest.raises(TrajectoryError, match="unknown trajectory"):
        make_trajectory("mars-01", 5)
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(TrajectoryError, match="columns"):
        load_kitti_gt(bad)
    assert cli.main(["simulate", "--output", str(tmp_path / "x"), "--scans", "5000", "--trajectory", "kitti-04",
                     "--no-progress"]) == 2  # seq 04 has 271 poses


# -- realism against real KITTI scans -----------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_simulated_hdl64_resembles_real_kitti_scans(kitti09, seed):
    """Same stretch of KITTI 09 as the real frames 10-11; two scene seeds so a lucky draw cannot pass it."""
    from rdmnet_core.sources.kitti import KittiSource

    real = [s.points for s in KittiSource(kitti09)][:2]
    sim, idx = build_simulator(_request(2, seed=seed))
    fake = [s.scan.points for s in sim.run(idx)]
    sensor = get_sensor("hdl64")
    a, b = scan_stats(real, sensor), scan_stats(fake, sensor)
    assert 0.85 < b.num_points / a.num_points < 1.15
    assert 0.7 < b.median_range / a.median_range < 1.4
    # Ring structure: points per (estimated) ring agree within 30 % on the median ring.
    ratio = b.ring_counts[1:-2] / np.maximum(a.ring_counts[1:-2], 1)
    assert 0.7 < np.median(ratio) < 1.3
    # Range histograms overlap (total variation distance over the range bins; 0 = identical, 1 = disjoint).
    tv = 0.5 * np.sum(np.abs(a.range_hist - b.range_hist) * np.diff(RANGE_BINS))
    assert tv < 0.3
    # Both scans have ground and walls: near-horizontal surfaces in similar shares.
    assert abs(a.nz_hist[-2:].sum() - b.nz_hist[-2:].sum()) / a.nz_hist[-2:].sum() < 0.5
    rings = estimate_rings(fake[0].astype(np.float64), sensor)
    assert rings.min() >= 0 and rings.max() <= 63


def test_compare_real_writes_the_plot(kitti09, tmp_path):
    plot = tmp_path / "cmp.png"
    assert cli.main(["simulate", "--compare-real", str(kitti09), "--scans", "1", "--plot", str(plot)]) == 0
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and 20_000 < plot.stat().st_size < 300_000


def test_smoothed_path_removes_rotation_rate_steps_and_keeps_the_path():
    """Trajectory.smoothed: GNSS-like pitch noise at every 10 Hz sample (rotation-rate steps a sweep cannot
    follow) is averaged out over a few metres, while the path stays where it was (cm) and keeps its length."""
    from scipy.spatial.transform import Rotation

    from rdmnet_core.sim.trajectory import Trajectory, TrajectoryError, straight_trajectory

    base = straight_trajectory(400, seed=3)  # with its gentle road slopes
    rng = np.random.default_rng(5)
    noisy = base.poses.copy()
    noise = Rotation.from_euler("y", rng.normal(0.0, 0.05, (len(noisy), 1)), degrees=True)
    noisy[:, :3, :3] = (Rotation.from_matrix(noisy[:, :3, :3]) * noise).as_matrix()
    traj = Trajectory(base.times, noisy, "noisy loop")
    smooth = traj.smoothed(2.0)

    def pitch_rate_steps(t: Trajectory) -> float:  # deg/s change between consecutive intervals
        pitch = Rotation.from_matrix(t.poses[:, :3, :3]).as_euler("ZYX", degrees=True)[:, 1]
        rate = np.diff(pitch) / np.diff(t.times)
        return float(np.median(np.abs(np.diff(rate))))

    # Compared on the same 0.1 s grid: the smoothed path resampled at the original times.
    resampled = Trajectory(base.times, smooth.interpolate(base.times), "resampled")
    assert pitch_rate_steps(resampled) < 0.2 * pitch_rate_steps(traj)
    inner = slice(20, -20)  # the kernel is one-sided at the ends
    assert np.abs(resampled.poses[inner, :3, 3] - base.poses[inner, :3, 3]).max() < 0.02
    assert abs(smooth.arc_length()[-1] - traj.arc_length()[-1]) < 0.01 * traj.arc_length()[-1]
    assert np.all(np.diff(smooth.times) > 0)
    with pytest.raises(TrajectoryError):
        traj.smoothed(0.0)


def test_recorded_paths_are_made_drivable_where_their_heights_are_artefacts(shared_data):
    """KITTI 08's ground truth climbs 8 m over its first 5.6 m of travel with the vehicle level (the GNSS/INS
    settling): as recorded, the simulator would build a 55 deg ramp street there. Trajectory.drivable removes the
    steps beyond the grade bound from every later height and leaves every other path exactly as recorded."""
    from rdmnet_core.sim.trajectory import HEIGHT_NOISE_BAND, MAX_GRADE

    gt_dir = shared_data / "kitti_odometry_gt_poses"
    recorded = make_trajectory("kitti-08", 0, gt_dir=gt_dir, max_grade=None)
    road = make_trajectory("kitti-08", 0, gt_dir=gt_dir)
    z0, z = recorded.poses[:, 2, 3], road.poses[:, 2, 3]
    assert z0[60] - z0[16] > 7.5 and abs(z[60] - z[16]) < 1.0
    s = road.arc_length()
    first = slice(0, 400)  # every pair of samples of the first 400: within the grade bound plus the noise band
    dz = np.abs(z[first, None] - z[None, first])
    assert np.all(dz <= MAX_GRADE * np.abs(s[first, None] - s[None, first]) + HEIGHT_NOISE_BAND + 1e-9)
    # Only heights change, and after the artefact (frame 104) the path keeps its shape, 10 m lower.
    assert np.array_equal(road.poses[:, :2], recorded.poses[:, :2]) and np.array_equal(road.poses[:, 3], recorded.poses[:, 3])
    assert np.ptp(z0[105:] - z[105:]) < 1e-9 and 9.5 < z0[-1] - z[-1] < 10.5
    # Real roads pass untouched: the training paths and the sequences without artefacts, bit for bit.
    for name in ("kitti-00", "kitti-02", "kitti-05", "kitti-09"):
        assert np.array_equal(make_trajectory(name, 0, gt_dir=gt_dir).poses,
                              make_trajectory(name, 0, gt_dir=gt_dir, max_grade=None).poses), name
    with pytest.raises(TrajectoryError):
        recorded.drivable(0.0)
    # The simulator drives the drivable path unless told otherwise; simulation.yaml records the bound.
    sim, _ = build_simulator(_request(2, trajectory="kitti-08", start_index=16, stride=44, trajectory_dir=gt_dir))
    assert np.array_equal(sim.trajectory.poses, road.poses)
    sim, _ = build_simulator(_request(2, trajectory="kitti-08", start_index=16, stride=44, trajectory_dir=gt_dir,
                                      max_grade=None))
    assert np.array_equal(sim.trajectory.poses, recorded.poses)
