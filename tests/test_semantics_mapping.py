"""The map's semantic channels: the semantic L1, mapping fits the instances' codes, L_sc puts a
mislabelled view right, merged ids are recoded, and the map's rendered ids as the prior."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from stamics_warp.config import MappingConfig
from stamics_warp.gaussians import GaussianMap
from stamics_warp.keyframes import Keyframe
from stamics_warp.losses import semantic_l1
from stamics_warp.mapping import LateTarget, SemanticLoss, map_frames
from stamics_warp.render import render_map
from stamics_warp.semantics.codes import InstanceCodes
from stamics_warp.semantics.config import SemanticsConfig
from stamics_warp.semantics.map_semantics import (
    MapSemantics,
    SemanticTarget,
    block_weights,
    decode_id_image,
    encode_id_image,
    upsample_ids,
)
from stamics_warp.semantics.masks import mask_index_map, mask_overlaps
from test_tracking import K, SETTINGS, observe, small_motion, wall_map

C = 16


def test_semantic_l1_matches_its_definition():
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(6, 7, C, generator=g)
    sil = torch.rand(6, 7, generator=g)
    target = torch.randn(6, 7, C, generator=g)
    has = torch.rand(6, 7, generator=g) > 0.3
    total, count = semantic_l1(feats, sil, target, has, 0.4)
    mask = has & (sil > 0.4)
    torch.testing.assert_close(total, (feats - target).abs().mean(-1)[mask].sum())
    assert float(count) == int(mask.sum())


def halves(h: int = K.height, w: int = K.width, left: int = 1, right: int = 2) -> torch.Tensor:
    ids = torch.full((h, w), left, dtype=torch.int64)
    ids[:, w // 2:] = right
    return ids


def semantic_wall(codes: InstanceCodes, init_ids: torch.Tensor) -> GaussianMap:
    """test_tracking's wall, each Gaussian starting with the code of the pixel it projects to at the
    identity camera."""
    gmap = wall_map()
    u = (K.fx * gmap.means[:, 0] / gmap.means[:, 2] + K.cx).round().long().clamp(0, K.width - 1)
    v = (K.fy * gmap.means[:, 1] / gmap.means[:, 2] + K.cy).round().long().clamp(0, K.height - 1)
    gmap.features = codes.encode(init_ids[v, u]).contiguous()
    return gmap


def decoded_render(gmap: GaussianMap, codes: InstanceCodes, w2c: torch.Tensor) -> torch.Tensor:
    out = render_map(gmap, w2c, K)
    ids = codes.decode(out.features / out.silhouette.clamp_min(1e-3)[..., None])
    return torch.where(out.silhouette > 0.9, ids, torch.zeros_like(ids))


def test_mapping_fits_the_targets_codes():
    codes = InstanceCodes(C)
    codes.add([1, 2])
    gmap = semantic_wall(codes, torch.zeros(K.height, K.width, dtype=torch.int64) + 1)  # everything starts as 1
    gmap.features = torch.zeros_like(gmap.features)  # ... or rather as nothing
    views = [torch.eye(4), small_motion(0.05, 0.02)]
    frames = []
    for w in views:
        rgb, depth = observe(wall_map(), w)
        truth = halves()
        frames.append(Keyframe(len(frames), w, rgb, depth, SemanticTarget(truth, updated=True)))
    cfg = MappingConfig(iters=60, lr_features=0.05, lr_means=0.0, lr_colors=0.0, lr_opacity=0.0, lr_log_radii=0.0)
    map_frames(gmap, frames, K, cfg, SETTINGS, torch.Generator().manual_seed(0), semantics=SemanticLoss(codes))
    ids = decoded_render(gmap, codes, torch.eye(4))
    seen = ids > 0
    assert float(seen.float().mean()) > 0.9
    assert float((ids[seen] == halves()[seen]).float().mean()) > 0.97


def test_semantic_pass_at_the_front_ends_resolution_fits_the_codes_and_leaves_the_geometry():
    """SemanticLoss.stride 2: the semantic term on a channels-only pass at every 2nd pixel. The
    map's decoded render matches the targets at the full resolution, and the geometry and colours
    are exactly those of mapping without semantics (the pass sees them detached)."""
    codes = InstanceCodes(C)
    codes.add([1, 2])
    views = [torch.eye(4), small_motion(0.05, 0.02)]
    frames = []
    for w in views:
        rgb, depth = observe(wall_map(), w)
        frames.append(Keyframe(len(frames), w, rgb, depth, SemanticTarget(halves(), updated=True)))
    cfg = MappingConfig(iters=60, lr_features=0.05)
    maps = {}
    for name, sem in (("none", None), ("strided", SemanticLoss(codes, stride=2))):
        gmap = semantic_wall(codes, torch.ones(K.height, K.width, dtype=torch.int64))
        gmap.features = torch.zeros_like(gmap.features)
        map_frames(gmap, frames, K, cfg, SETTINGS, torch.Generator().manual_seed(0), semantics=sem)
        maps[name] = gmap
    for n in ("means", "log_radii", "opacity_logits", "colors"):
        torch.testing.assert_close(getattr(maps["strided"], n), getattr(maps["none"], n), rtol=0, atol=0, msg=n)
    ids = decoded_render(maps["strided"], codes, torch.eye(4))
    seen = ids > 0
    assert float(seen.float().mean()) > 0.9
    # 0.958 measured: a 2-pixel seam along the boundary, which the pass sees at half the resolution
    assert float((ids[seen] == halves()[seen]).float().mean()) > 0.95


def test_a_late_target_joins_the_iterations_once_it_is_made():
    """The overlapped pipeline: the current frame's target is made at iteration 10 of 60 (a new
    instance id among them, so the code tables grow mid-run); before that the frame maps without
    one, after it the target is on the keyframe, the Gaussians' channels are what ``apply`` made
    them and the remaining iterations fit the target."""
    codes = InstanceCodes(C)
    codes.add([1])
    gmap = semantic_wall(codes, torch.ones(K.height, K.width, dtype=torch.int64))
    gmap.features = torch.zeros_like(gmap.features)
    rgb, depth = observe(wall_map(), torch.eye(4))
    frame = Keyframe(0, torch.eye(4), rgb, depth, None)
    calls = []

    def resolve():
        calls.append("resolve")
        codes.add([1, 2])  # the front end met a new instance
        return SemanticTarget(halves(), updated=False)

    def apply(features, means, target):
        calls.append("apply")
        assert target is not None and frame.target is target
        return features + 0.0

    cfg = MappingConfig(iters=60, lr_features=0.05, lr_means=0.0, lr_colors=0.0, lr_opacity=0.0, lr_log_radii=0.0)
    late = LateTarget(10, resolve, apply)
    map_frames(gmap, [frame], K, cfg, SETTINGS, torch.Generator().manual_seed(0), semantics=SemanticLoss(codes),
               late=late)
    assert calls == ["resolve", "apply"]
    assert frame.target is late.target() and calls == ["resolve", "apply"]  # made once
    ids = decoded_render(gmap, codes, torch.eye(4))
    seen = ids > 0
    assert float(seen.float().mean()) > 0.9
    assert float((ids[seen] == halves()[seen]).float().mean()) > 0.97
    with pytest.raises(ValueError, match="late target needs"):
        map_frames(gmap, [frame], K, cfg, SETTINGS, torch.Generator(), iters=1, late=late)


def test_ids_upsampled_to_the_frame_repeat_each_block():
    rng = np.random.default_rng(0)
    small = rng.integers(0, 9, size=(17, 30))
    for factor, shape in ((4, (70, 123)), (1, (17, 30)), (3, (51, 92))):
        blocks = np.repeat(np.repeat(small, factor, axis=0), factor, axis=1)
        full = np.pad(blocks, ((0, shape[0] - blocks.shape[0]), (0, shape[1] - blocks.shape[1])), mode="edge")
        assert np.array_equal(upsample_ids(small, factor, shape), full)
        assert np.array_equal(upsample_ids(torch.from_numpy(small), factor, shape).numpy(), full)  # tensors alike
        # each small pixel's weight is the number of full-size pixels it became
        w = block_weights(factor, small.shape, shape)
        for k in range(9):
            assert int(w[small == k].sum()) == int((full == k).sum())


def test_consistency_iterations_put_a_mislabelled_view_right():
    """The only view of the wall's right half labelled it 1 (a per-frame mistake), and its
    Gaussians started with that code. Once the window's graph says 2 (S_updated replaces the
    frame's target), the consistency iterations with L_sc flip the map's right half to 2; the
    same iterations on the per-frame labels leave it wrong. As in the SLAM loop (geometry_grad
    off) the iterations step the channels only: the geometry and colours come out unchanged."""
    codes = InstanceCodes(C)
    codes.add([1, 2])
    per_frame = torch.ones(K.height, K.width, dtype=torch.int64)  # the mistake: all one instance
    truth = halves()
    rgb, depth = observe(wall_map(), torch.eye(4))
    sc = SemanticsConfig()
    cfg = MappingConfig()  # every learning rate as configured: features_only keeps the geometry
    loss = SemanticLoss(codes, sc.map_weight, sc.consistency_weight, sc.silhouette_threshold)
    results = {}
    for updated in (False, True):
        gmap = semantic_wall(codes, per_frame)
        target = SemanticTarget(per_frame.clone(), updated=False)
        if updated:  # what MapSemantics does when the window closes
            target.ids, target.updated = truth.clone(), True
        frame = Keyframe(0, torch.eye(4), rgb, depth, target)
        before = {n: getattr(gmap, n).clone() for n in ("means", "log_radii", "opacity_logits", "colors")}
        map_frames(gmap, [frame], K, cfg, SETTINGS, torch.Generator().manual_seed(0), iters=sc.consistency_iters,
                   semantics=loss, in_order=True, features_only=True)
        for name, value in before.items():
            torch.testing.assert_close(getattr(gmap, name), value, rtol=0, atol=0, msg=name)
        ids = decoded_render(gmap, codes, torch.eye(4))
        right = (truth == 2) & (ids > 0)
        results[updated] = float((ids[right] == 2).float().mean())
    assert results[False] < 0.05, results  # the per-frame labels keep the mistake
    assert results[True] > 0.95, results  # S_updated and L_sc put it right
    with pytest.raises(ValueError, match="semantic terms"):
        map_frames(gmap, [frame], K, cfg, SETTINGS, torch.Generator(), iters=1, features_only=True)


def test_merged_ids_are_recoded_in_the_map():
    sem = MapSemantics(SemanticsConfig(channels=C), torch.device("cpu"))
    sem.codes.add([3, 5, 8])
    feats = torch.stack([sem.codes.code(3), 0.8 * sem.codes.code(5), sem.codes.code(8)])
    sem.aliases[5] = 3
    sem.codes.retire(5)
    out = sem.recode_merged(feats, {5: 3})
    decoded = sem.codes.decode(out)
    assert decoded.tolist() == [3, 3, 8]
    torch.testing.assert_close(out[1], 0.8 * sem.codes.code(3))  # its projection moved, not its strength
    torch.testing.assert_close(out[2], feats[2])  # the others untouched


def test_rendered_ids_vote_only_where_the_depths_agree():
    sem = MapSemantics(SemanticsConfig(channels=C), torch.device("cpu"))
    sem.codes.add([4, 6])
    h, w = 4, 6
    feats = sem.codes.encode(torch.tensor([[4] * 3 + [6] * 3] * h))
    sil = torch.ones(h, w)
    depth_render = torch.full((h, w), 2.0)
    depth_obs = depth_render.clone()
    depth_obs[0, 0] = 1.5  # something new in front of the map there
    depth_obs[1, 1] = 0.0  # no measurement
    ids = sem.rendered_ids(feats, sil, depth_render, depth_obs)
    assert int(ids[0, 0]) == 0 and int(ids[1, 1]) == 0 and int(ids[2, 2]) == 4 and int(ids[3, 5]) == 6
    assert sem.rendered_ids(feats, sil * 0.4).max() == 0  # barely covered: no id


def test_mask_overlaps_share_of_each_mask():
    masks = torch.zeros(2, 4, 4, dtype=torch.bool)
    masks[0, :, :2] = True
    masks[1, :2, 2:] = True
    ids = np.zeros((4, 4), np.int64)
    ids[:, 0] = 7
    ids[:, 1:] = 9
    pids, overlap = mask_overlaps(mask_index_map(masks), 2, ids)
    assert pids.tolist() == [7, 9]
    torch.testing.assert_close(overlap, torch.tensor([[0.5, 0.5], [0.0, 1.0]]))


def test_id_images_survive_the_checkpoint_encoding():
    ids = np.random.default_rng(0).integers(0, 3000, (30, 40))
    assert np.array_equal(decode_id_image(encode_id_image(ids)), ids)
    with pytest.raises(ValueError, match="0..65535"):
        encode_id_image(np.array([[70000]]))
