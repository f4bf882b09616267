"""Indoor scenes of the simulator (issue #31, test scenes): closed, driven through free space, written by
``rdmnet simulate --scene``, and the street default left as it was."""

import numpy as np
import pytest
import yaml

from rdmnet_core import cli
from rdmnet_core.sim.indoor import INDOOR_SCENES, build_indoor
from rdmnet_core.sim.primitives import Boxes, Cylinders
from rdmnet_core.sim.sensors import get_sensor
from rdmnet_core.sim.simulator import Simulator


def _lap(kind, seed):
    """Scene, trajectory and layout of one full lap (plus a little) of the patrol."""
    scene, _, lay = build_indoor(kind, 2, seed)
    perimeter = 2 * (np.ptp(lay.corners[:, 0]) + np.ptp(lay.corners[:, 1]))
    return build_indoor(kind, int(perimeter / lay.speed / 0.1) + 10, seed)


@pytest.mark.parametrize("kind", INDOOR_SCENES)
def test_every_vlp16_beam_returns_within_the_scene(kind):
    scene, traj, lay = build_indoor(kind, 400, seed=1)
    sim = Simulator(traj, get_sensor("vlp16"), seed=1, scene=scene)
    # Ranges the closed scene allows: nothing beyond the far corner, and the room and the corridor within 25 m.
    far = 25.0 if kind != "garage" else float(np.hypot(*lay.size))
    for i in (0, 130, 260, 399):  # straights and turns
        poses = sim.sweep_poses(float(traj.times[i]))
        hits = sim.caster.cast(poses[:, :3, 3], poses[:, :3, :3], np.random.default_rng(i))
        assert np.isfinite(hits.t).all(), f"{kind}: {np.isinf(hits.t).sum()} rays leave the scene at sample {i}"
        assert hits.t.min() > 1.0 and hits.t.max() < far
        scan = sim.scan_at(float(traj.times[i]))
        # Only the 1 % random dropout and grazing-angle losses may remove returns.
        assert len(scan.scan) >= 0.97 * sim.sensor.num_rays


def _clearance(xy, boxes: Boxes, cyl: Cylinders, z_top):
    """Horizontal distance of points ``xy`` (N, 2) to the nearest primitive standing between the floor and
    ``z_top`` (the ceiling and ceiling fixtures above do not count)."""
    best = np.full(len(xy), np.inf)
    low = boxes.center[:, 2] - boxes.half[:, 2] < z_top
    for c, h, yaw in zip(boxes.center[low], boxes.half[low], boxes.yaw[low]):
        d = xy - c[:2]
        u = np.abs(np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1])
        v = np.abs(-np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1])
        best = np.minimum(best, np.hypot(np.maximum(u - h[0], 0), np.maximum(v - h[1], 0)))
    for c, r in zip(cyl.center, cyl.radius):
        best = np.minimum(best, np.linalg.norm(xy - c, axis=1) - r)
    return best


@pytest.mark.parametrize("kind", INDOOR_SCENES)
def test_patrol_stays_in_free_space(kind):
    for seed in range(4):
        scene, traj, lay = _lap(kind, seed)
        xy, z = traj.poses[:, :2, 3], traj.poses[:, 2, 3]
        assert np.all((xy > 0.5) & (xy < np.asarray(lay.size) - 0.5)), "patrol leaves the enclosure"
        assert np.allclose(z, lay.sensor_height) and z.max() < lay.ceiling - 0.5
        gap = _clearance(xy, scene.boxes, scene.cylinders, lay.sensor_height + 0.3)
        assert gap.min() > 0.6, f"{kind} seed {seed}: {gap.min():.2f} m from an obstacle"
        # A continuous walk / drive at the scene's speed, heading along the path, turns no sharper than designed.
        step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        assert np.allclose(step, lay.speed * 0.1, rtol=0.02)
        heading = np.unwrap(np.arctan2(traj.poses[:, 1, 0], traj.poses[:, 0, 0]))
        motion = np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0]))
        assert np.abs(np.angle(np.exp(1j * (motion - heading[:-1])))).max() < 0.2
        assert np.abs(np.diff(heading)).max() <= lay.speed * 0.1 / lay.turn_radius + 1e-6
        assert heading[-1] - heading[0] > 2 * np.pi - 0.3  # a whole lap: four turns


def test_simulate_writes_an_indoor_kitti_folder(tmp_path):
    from rdmnet_core.sources import open_source
    from rdmnet_core.sources.kitti import KittiSource

    out = tmp_path / "corridor"
    assert cli.main(["simulate", "--scene", "corridor", "--sensor", "vlp16", "--scans", "4", "--stride", "2",
                     "--seed", "3", "--output", str(out), "--no-progress"]) == 0
    kitti = KittiSource(out)
    scans = list(kitti)
    assert len(scans) == 4 and all(len(s.points) > 0.97 * 16 * 1800 for s in scans)
    assert max(np.linalg.norm(s.points, axis=1).max() for s in scans) < 25.0
    gt = kitti.ground_truth.poses
    assert np.allclose(gt[0], np.eye(4), atol=1e-9)
    assert np.allclose(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1), 1.4 * 0.2, atol=0.01)  # 1.4 m/s
    meta = yaml.safe_load((out / "simulation.yaml").read_text())
    assert meta["scene"] == "corridor" and meta["trajectory"] == "patrol" and meta["num_scans"] == 4
    bag = open_source(out / "bag")
    assert len(list(bag)) == 4 and np.allclose(bag.ground_truth.poses, gt, atol=1e-6)
    # A street path or traffic does not fit indoors: a clear error, not a scene the path runs through.
    for extra in (["--trajectory", "loop"], ["--moving-cars", "10"]):
        assert cli.main(["simulate", "--scene", "room", "--scans", "2", "--output", str(tmp_path / "bad"),
                         "--no-progress", *extra]) == 2
    assert not (tmp_path / "bad").exists()


def test_street_default_is_unchanged(tmp_path):
    """No --scene is the street, byte for byte the same as --scene street. (That the street output did not change
    with the indoor scenes was checked once against the simulator before them; stored digests are not kept here:
    the float32 scans depend on the CPU's numpy kernels, AVX2 or AVX-512.)"""
    args = ["simulate", "--scans", "3", "--sensor", "vlp16", "--trajectory", "loop", "--seed", "3",
            "--motion-distortion", "--moving-cars", "20", "--no-progress", "--no-bag"]
    for name, extra in (("default", []), ("street", ["--scene", "street"])):
        assert cli.main(args + ["--output", str(tmp_path / name)] + extra) == 0
    files = sorted(p.relative_to(tmp_path / "default") for p in (tmp_path / "default").rglob("*") if p.is_file())
    assert {"simulation.yaml", "poses.txt", "times.txt"} <= {str(f) for f in files} and len(files) >= 6
    for rel in files:
        assert (tmp_path / "default" / rel).read_bytes() == (tmp_path / "street" / rel).read_bytes(), rel
    meta = yaml.safe_load((tmp_path / "default" / "simulation.yaml").read_text())
    assert "scene" not in meta  # street runs write the file as before the indoor scenes
