"""Cameras: OpenCV conventions, depth accuracy against the ray test, rigs, textured planes."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from metadp_deploy.sim.cameras import (
    CameraIntrinsics,
    CameraSpec,
    SimCamera,
    center_crop,
    deproject,
    look_at,
    make_rig,
)
from metadp_deploy.sim.plant import PandaPlant, UR3Plant
from metadp_deploy.sim.world import SimWorld, pose_to_matrix

pytestmark = pytest.mark.sim


@pytest.fixture
def scene() -> Iterator[SimWorld]:
    w = SimWorld()
    w.add_table()
    w.add_box((0.03, 0.04, 0.03), (0.5, 0.05, 0.03, 0, 0, 0.3, 0.954), rgba=(1, 0, 0, 1))
    w.add_box((0.05, 0.02, 0.06), (0.42, -0.12, 0.06, 0, 0, -0.2, 0.98), rgba=(0, 1, 0, 1))
    w.add_box((0.02, 0.02, 0.02), (0.6, -0.05, 0.12, 0.2, 0.1, 0.0, 0.97), rgba=(0, 0, 1, 1))
    yield w
    w.close()


BOXES = (
    ((0.8, 0.8, 0.025), (0.0, 0.0, -0.025, 0, 0, 0, 1)),  # the table
    ((0.03, 0.04, 0.03), (0.5, 0.05, 0.03, 0, 0, 0.3, 0.954)),
    ((0.05, 0.02, 0.06), (0.42, -0.12, 0.06, 0, 0, -0.2, 0.98)),
    ((0.02, 0.02, 0.02), (0.6, -0.05, 0.12, 0.2, 0.1, 0.0, 0.97)),
)


def _exact_hits(world: SimWorld, cam: SimCamera, bodies: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Analytic ray/box intersections through every pixel centre: ``(body id (H, W), point (H, W, 3))``."""
    o, d = cam.pixel_rays()
    H, W = d.shape[:2]
    best_t = np.full((H, W), np.inf)
    best_id = np.full((H, W), -1)
    for (he, _), body in zip(BOXES, bodies, strict=True):
        Ti = np.linalg.inv(pose_to_matrix(world.body_pose(body)))
        oo = Ti[:3, :3] @ o + Ti[:3, 3]
        dd = d @ Ti[:3, :3].T
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-np.asarray(he) - oo) / dd
            t2 = (np.asarray(he) - oo) / dd
        t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
        hit = (t_near < t_far) & (t_near > 0) & (t_near < best_t)
        best_t[hit] = t_near[hit]
        best_id[hit] = body
    return best_id, o + d * best_t[..., None]


def _interior(ids: np.ndarray, r: int = 2) -> np.ndarray:
    """Pixels whose (2r+1)² neighbourhood sees the same body (away from silhouettes)."""
    ok = ids >= 0
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            ok &= np.roll(np.roll(ids, dy, 0), dx, 1) == ids
    ok[:r] = ok[-r:] = False
    ok[:, :r] = ok[:, -r:] = False
    return ok


@pytest.mark.parametrize("rig", ["paper", "rlbench"])
def test_deprojected_depth_lands_on_the_surface(rig: str) -> None:
    """Depth deprojected with the reported K and T_world_cam is within 1 mm of the exact box surfaces."""
    with SimWorld() as world:
        bodies = [world.add_box(he, pose) for he, pose in BOXES]
        arm = PandaPlant(world)
        arm.reset_joints(np.array([2.2, -0.5, 0.0, -2.3, 0.0, 1.8, 0.785]))  # hand out of the static views
        cams = make_rig(rig, world, workspace_center=(0.5, 0.0, 0.05), wrist=(arm.body, arm.flange_link))
        for cam in cams:
            if cam.name == "wrist":
                arm.reset_joints(np.array([0.0, 0.2, 0.0, -2.0, 0.0, 2.2, 0.785]))  # look down at the boxes
            f = cam.render()
            ids, truth = _exact_hits(world, cam, bodies)
            mask = _interior(ids) & (f.segmentation == ids)
            assert mask.sum() > 0.3 * mask.size, cam.name
            for depth, scale in ((f.depth, 1.0), (f.depth_mm, 0.001)):
                pts = deproject(depth.astype(np.float32) * np.float32(scale), f.K, f.T_world_cam)
                err = np.linalg.norm(pts - truth, axis=-1)[mask]
                assert err.max() < 1e-3, f"{cam.name}: max {err.max() * 1e3:.3f} mm"
            pointcloud = pytest.importorskip("metadp_deploy.pointcloud")
            org = pointcloud.depth_to_points(f.depth_mm, f.K, f.T_world_cam, 0.001, organized=True)
            err = np.linalg.norm(org - truth, axis=-1)[mask]
            assert err.max() < 1e-3, f"{cam.name} via pointcloud: max {err.max() * 1e3:.3f} mm"
            if cam.name == "wrist":
                continue  # the hand's collision hulls (larger than its meshes) hide some table from rays
            # the ray test agrees on the table to 1 mm (it is off by up to ~3 mm on small boxes)
            table = mask & (ids == bodies[0])
            table[::, 1::4] = False  # a sample of the pixels is enough
            table[1::4] = False
            o, dirs = cam.pixel_rays()
            hit_ids, hits, _ = world.ray_test(
                np.broadcast_to(o, (int(table.sum()), 3)), o + dirs[table] * 4.0
            )
            on_table = hit_ids == bodies[0]
            assert (
                on_table.mean() > 0.99
            )  # the few others hit the arm's collision hulls (larger than its meshes)
            assert np.abs(hits[on_table] - truth[table][on_table]).max() < 1e-3


def test_projection_follows_opencv_k(scene: SimWorld) -> None:
    """The centroid of a small box's mask is where K and T_world_cam project its centre (sub-pixel)."""
    intr = CameraIntrinsics(320, 240, 300.0, 310.0, 150.3, 125.7)
    T = look_at([0.9, 0.3, 0.6], [0.6, -0.05, 0.12])
    f = SimCamera(scene, CameraSpec("probe", intr, T_world_cam=T)).render()
    blue = 3  # body ids: table 0, boxes 1..3
    v, u = np.nonzero(f.segmentation == blue)
    assert u.size > 50
    p_cam = (np.linalg.inv(T) @ np.array([*scene.body_pose(blue)[:3], 1.0]))[:3]
    uv = (intr.K @ p_cam)[:2] / p_cam[2]
    # a cube's silhouette centroid is within a fraction of a pixel of its projected centre at this size
    assert abs(u.mean() - uv[0]) < 0.5 and abs(v.mean() - uv[1]) < 0.5


def test_frames_have_the_documented_types(scene: SimWorld) -> None:
    cam = make_rig("paper", scene, workspace_center=(0.5, 0.0, 0.05))[0]
    f = cam.render()
    assert f.rgb.shape == (480, 640, 3) and f.rgb.dtype == np.uint8
    assert f.depth.shape == (480, 640) and f.depth.dtype == np.float32
    assert f.depth_mm.dtype == np.uint16 and f.depth_scale == 0.001
    np.testing.assert_allclose(f.depth_mm[f.depth > 0] * 0.001, f.depth[f.depth > 0], atol=5e-4)
    crop = center_crop(f, (256, 256))
    assert crop.rgb.shape == (256, 256, 3)
    np.testing.assert_allclose(crop.K[:2, 2], f.K[:2, 2] - [192, 112])
    np.testing.assert_array_equal(crop.depth_mm, f.depth_mm[112:368, 192:448])


def test_noise_and_dropout(scene: SimWorld) -> None:
    intr = CameraIntrinsics.from_fov(128, 128, 50.0)
    spec = CameraSpec(
        "n", intr, T_world_cam=look_at([1.0, 0.0, 0.6], [0.5, 0, 0]), depth_noise=0.002, dropout=0.1
    )
    cam = SimCamera(scene, spec)
    with pytest.raises(ValueError, match="need an rng"):
        cam.render()
    clean = SimCamera(scene, CameraSpec("c", intr, T_world_cam=spec.T_world_cam)).render()
    a = cam.render(np.random.default_rng(0))
    b = cam.render(np.random.default_rng(0))
    np.testing.assert_array_equal(a.depth, b.depth)  # seeded
    dropped = (a.depth == 0) & (clean.depth > 0)
    assert 0.07 < dropped.mean() < 0.13
    both = (a.depth > 0) & (clean.depth > 0)
    assert 0.0005 < np.std(a.depth[both] - clean.depth[both]) < 0.005


def test_bad_camera_specs() -> None:
    with pytest.raises(ValueError, match="T_world_cam"):
        CameraSpec("x", CameraIntrinsics.from_fov(64, 64, 40))
    with pytest.raises(ValueError, match="near < far"):
        CameraSpec("x", CameraIntrinsics.from_fov(64, 64, 40), T_world_cam=np.eye(4), near=1.0, far=0.5)
    with pytest.raises(ValueError, match="fov_y_deg"):
        CameraIntrinsics.from_fov(64, 64, 0.0)
    with pytest.raises(ValueError, match="unknown rig"), SimWorld() as w:
        make_rig("kinect", w, workspace_center=(0, 0, 0))


def test_textured_plane_follows_the_flange_and_shows_its_image() -> None:
    with SimWorld() as world:
        arm = UR3Plant(world)
        img = np.zeros((60, 80, 3), np.uint8)
        img[:, :40] = (255, 0, 0)  # left half red, right half white
        img[:, 40:] = 255
        # the board faces away from the robot: its z axis (into the board) points back at the flange
        T_flange_board = np.diag([1.0, -1.0, -1.0, 1.0])
        T_flange_board[:3, 3] = [-0.04, 0.03, 0.18]
        from metadp_deploy.sim.world import matrix_to_pose

        board = world.add_textured_plane(
            img, (0.08, 0.06), matrix_to_pose(T_flange_board), attach_to=(arm.body, arm.flange_link)
        )
        for q in (arm.joint_positions(), arm.joint_positions() + 0.2):
            arm.reset_joints(q)
            world.step()
            T_world_board = pose_to_matrix(world.body_pose(board))
            expected = pose_to_matrix(arm.flange_pose()) @ T_flange_board
            np.testing.assert_allclose(T_world_board, expected, atol=1e-5)
        # look at the board's textured side (-z of the board frame) from 0.25 m
        T_cam = T_world_board.copy()
        T_cam[:3, 3] = T_world_board[:3, 3] + T_world_board[:3, :3] @ np.array([0.04, 0.03, -0.25])
        intr = CameraIntrinsics.from_fov(160, 120, 30.0)
        f = SimCamera(world, CameraSpec("b", intr, T_world_cam=T_cam)).render()
        # board x (image width) is camera x: the board's left half renders red, its right half white/grey
        cols = np.nonzero(f.segmentation[60] == board)[0]
        assert cols.size > 40
        left = f.rgb[60, cols[: cols.size // 3]].astype(int)
        right = f.rgb[60, cols[-cols.size // 3 :]].astype(int)
        assert np.all(left[:, 0] > left[:, 1] + 60)  # red
        assert np.all(np.abs(right[:, 0] - right[:, 1]) < 10) and right[:, 1].min() > 100  # white (shaded)
        with pytest.raises(TypeError, match="uint8"):
            world.add_textured_plane(img.astype(np.float32), (0.1, 0.1), (0, 0, 0, 0, 0, 0, 1))
