"""Tests of view sets and first-view normalisation (z3d.data.view_sets)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from z3d.data.sample import stack_views
from z3d.data.view_sets import ViewSetDataset, normalize_to_first_view
from z3d.geometry.cameras import invert_rigid
from z3d.geometry.projection import unproject_depth

RES = 56

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def world(box_world: Path) -> Path:
    return box_world


def test_view_sets(world):
    ds = ViewSetDataset(world, "train", num_views=3)
    assert len(ds) == 12  # one per (scene, anchor)
    item = ds[7]
    assert item.images.shape == (3, 3, RES, RES) and item.valid.any()
    again = ViewSetDataset(world, "train", num_views=3)[7]
    torch.testing.assert_close(item.cam_from_world, again.cam_from_world)  # seeded per item
    header_cfw = torch.from_numpy(ds.headers[1].cam_from_world[1].astype(np.float32))
    torch.testing.assert_close(item.cam_from_world[0], header_cfw)  # anchor first: scene 1, view 1
    with pytest.raises(ValueError, match="num_views"):
        ViewSetDataset(world, "train", num_views=7)
    with pytest.raises(ValueError, match="overlap_range"):
        ViewSetDataset(world, "train", num_views=2, overlap_range=(0.5, 0.2))
    with pytest.raises(FileNotFoundError, match="ood"):
        ViewSetDataset(world, "ood", num_views=2)


def test_normalize_to_first_view(world):
    ds = ViewSetDataset(world, "train", num_views=3)
    batch = normalize_to_first_view(stack_views([ds[0], ds[8]]))
    # The first camera is the identity pose: zero translation, quaternion (0, 0, 0, 1).
    torch.testing.assert_close(
        batch.pose_enc[:, 0, :7], torch.tensor([0.0] * 6 + [1.0]).expand(2, 7), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(batch.cam_from_first[:, 0], torch.eye(4).expand(2, 4, 4), atol=1e-5, rtol=0)
    # Unit mean distance of the valid GT points to the first camera.
    dist = batch.points.norm(dim=-1)
    for b in range(2):
        assert dist[b][batch.valid[b]].mean().item() == pytest.approx(1.0, rel=1e-4)
    # Points mapped into each view's camera have that view's (normalised) depth as z.
    homo = torch.cat([batch.points, torch.ones_like(batch.points[..., :1])], dim=-1)  # [B, S, H, W, 4]
    in_cam = torch.einsum("bsij,bshwj->bshwi", batch.cam_from_first, homo)[..., 2]
    torch.testing.assert_close(in_cam[batch.valid], batch.depth[batch.valid], atol=1e-4, rtol=1e-4)
    # And they are the first view's own unprojection there (frame 0 = camera 0).
    K0 = ds[0].K[0]
    own = unproject_depth(batch.depth[0, 0].double(), K0.double()).float()
    torch.testing.assert_close(batch.points[0, 0], own, atol=1e-4, rtol=1e-4)
    # Relative translations are scaled like the points.
    raw = ds[0].cam_from_world.double()
    rel = (raw[1] @ invert_rigid(raw[0]))[:3, 3] / batch.scale[0].double()
    torch.testing.assert_close(batch.cam_from_first[0, 1, :3, 3].double(), rel, atol=1e-4, rtol=1e-4)
