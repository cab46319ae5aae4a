"""Tests of paper_repro.core.encoders: shapes, crops in train vs eval, config round trips."""

import json

import pytest
import torch

from paper_repro.core.encoders import (
    ImageEncoder,
    ImageEncoderConfig,
    LowDimEncoder,
    LowDimEncoderConfig,
    crop_images,
    default_encoder,
    make_encoder,
)

SMALL_CNN = dict(channels=(8, 8), strides=(2, 2), groups=4, num_keypoints=4, feature_dim=16)
IMAGE_SHAPES = {"agentview_image": (20, 20, 3), "wrist_image": (20, 20, 3), "robot0_eef_pos": (3,)}


def image_obs(batch, steps=2):
    torch.manual_seed(0)
    return {k: torch.rand(batch, steps, *s) for k, s in IMAGE_SHAPES.items()}


def test_lowdim_concatenates_in_config_order():
    enc = LowDimEncoder(LowDimEncoderConfig({"a": (2,), "b": (1,)}, n_obs_steps=2))
    obs = {"b": torch.tensor([[[5.0], [6.0]]]), "a": torch.tensor([[[1.0, 2.0], [3.0, 4.0]]])}
    assert enc.cond_dim == 6 and not list(enc.parameters())
    assert enc(obs).tolist() == [[1.0, 2.0, 5.0, 3.0, 4.0, 6.0]]


def test_lowdim_mlp_and_round_trip():
    enc = LowDimEncoder(LowDimEncoderConfig({"a": (2,)}, n_obs_steps=3, hidden_dims=(32, 8)))
    obs = {"a": torch.randn(5, 3, 2)}
    assert enc(obs).shape == (5, 8) and enc.cond_dim == 8
    again = make_encoder(json.loads(json.dumps(enc.config)))
    again.load_state_dict(enc.state_dict())
    assert torch.equal(again(obs), enc(obs))


def test_image_encoder_shape_and_round_trip():
    enc = ImageEncoder(ImageEncoderConfig(IMAGE_SHAPES, n_obs_steps=2, **SMALL_CNN)).eval()
    obs = image_obs(4)
    assert enc.cond_dim == 2 * (2 * 16 + 3)
    assert enc(obs).shape == (4, enc.cond_dim)
    assert enc.crop_sizes["agentview_image"] == (18, 18)
    again = make_encoder(json.loads(json.dumps(enc.config))).eval()
    again.load_state_dict(enc.state_dict())
    assert torch.equal(again(obs), enc(obs))


def test_crop_centre_and_random():
    x = torch.arange(2 * 6 * 6).view(2, 6, 6, 1)
    centre = crop_images(x, (4, 4), random=False)
    assert torch.equal(centre, x[:, 1:5, 1:5])
    torch.manual_seed(0)
    crops = crop_images(x.repeat(50, 1, 1, 1), (4, 4), random=True)
    corners = {(int(c[0, 0, 0]) % 36) for c in crops}
    assert len(corners) > 1  # offsets vary per image
    for c in crops:  # every random crop is a contiguous window of its image
        top, left = divmod(int(c[0, 0, 0]) % 36, 6)
        assert top <= 2 and left <= 2
        image = int(c[0, 0, 0]) // 36
        assert torch.equal(c, x[image, top : top + 4, left : left + 4])


def test_image_encoder_random_in_train_deterministic_in_eval():
    enc = ImageEncoder(ImageEncoderConfig(IMAGE_SHAPES, n_obs_steps=2, **SMALL_CNN))
    obs = image_obs(3)
    enc.train()
    assert not torch.equal(enc(obs), enc(obs))
    enc.eval()
    assert torch.equal(enc(obs), enc(obs))


@pytest.mark.parametrize("crop_fraction", [1.0, 0.9])
def test_image_encoder_leaves_its_input_unchanged(crop_fraction):
    """The CNN's input is standardised in place on the encoder's own NCHW copy, never on the
    caller's (normalised) images, whatever the crop, in training and in eval."""
    enc = ImageEncoder(ImageEncoderConfig(IMAGE_SHAPES, crop_fraction=crop_fraction,
                                          **SMALL_CNN))
    obs = image_obs(3)
    before = {k: v.clone() for k, v in obs.items()}
    for mode in (enc.train, enc.eval):
        mode()
        enc(obs)
        assert all(torch.equal(obs[k], before[k]) for k in obs)
    enc.eval()  # and the CNN sees (x * 2 - 1) of the centre crop, channels first
    cam = enc.cameras["agentview_image"]
    size = enc.crop_sizes["agentview_image"]
    x = crop_images(obs["agentview_image"].flatten(0, 1), size, random=False)
    want = cam(x.permute(0, 3, 1, 2) * 2.0 - 1.0).view(3, 2, -1)  # (B, To, feature_dim)
    got = enc(obs).view(3, 2, -1)[:, :, : want.shape[-1]]  # per step: agentview first
    assert torch.allclose(got, want, atol=1e-6)


def test_default_encoder_and_validation():
    assert isinstance(default_encoder({"a": (2,)}), LowDimEncoder)
    assert isinstance(default_encoder(IMAGE_SHAPES, **SMALL_CNN), ImageEncoder)
    with pytest.raises(ValueError, match="must have shape"):
        LowDimEncoderConfig({"a": (2, 3)})
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        ImageEncoderConfig({"agentview_image": (20, 20)})
    with pytest.raises(ValueError, match="groups"):
        ImageEncoderConfig(IMAGE_SHAPES, channels=(6,), strides=(2,), groups=4)
    with pytest.raises(ValueError, match="unknown encoder kind"):
        make_encoder({"kind": "vit"})
    with pytest.raises(ValueError, match="bad lowdim encoder config"):
        make_encoder({"kind": "lowdim", "obs_shapes": {"a": [2]}, "width": 3})


# ----------------------------------------------------------------------------- frozen keypoints

TINY_KP = dict(channels=(4, 8), kernels=(5, 3), strides=(2, 2), num_keypoints=3)


def test_keypoint_net_shape_range_and_determinism():
    from paper_repro.core.encoders import KeypointNet, KeypointNetConfig

    net = KeypointNet(KeypointNetConfig(**TINY_KP)).eval()
    x = torch.rand(5, 20, 24, 3)
    out = net(x)
    assert out.shape == (5, 6) and net.feature_dim == 6
    assert out.abs().max() <= 1.0 and torch.equal(out, net(x))
    with pytest.raises(ValueError, match=r"\(N, H, W, 3\)"):
        net(torch.rand(5, 3, 20, 24))
    with pytest.raises(ValueError, match="one entry per conv"):
        KeypointNetConfig(channels=(4, 8), kernels=(3,), strides=(1, 1))
    with pytest.raises(ValueError, match="num_keypoints"):
        KeypointNetConfig(num_keypoints=0)


def test_keypoints_follow_a_bright_spot():
    """A spatial-softmax keypoint is an expected pixel position: with a heat map that
    grows with brightness it moves with the bright spot."""
    from paper_repro.core.encoders import SpatialSoftmax

    ss = SpatialSoftmax(1, 1)
    with torch.no_grad():
        ss.heatmaps.weight.fill_(50.0)
        ss.heatmaps.bias.zero_()
    left = torch.zeros(1, 1, 9, 9)
    left[..., 4, 0] = 1.0
    right = torch.zeros(1, 1, 9, 9)
    right[..., 4, 8] = 1.0
    assert ss(left)[0, 0] < -0.9 and ss(right)[0, 0] > 0.9
    assert abs(ss(left)[0, 1]) < 1e-4


def test_keypoint_head_reads_each_camera_and_keeps_the_order():
    from paper_repro.core.encoders import KeypointHead, KeypointHeadConfig, SpatialSoftmax

    shapes = {"agentview_featmap": (5, 7, 8), "robot0_eef_pos": (3,), "wrist_featmap": (5, 7, 8)}
    head = KeypointHead(KeypointHeadConfig(shapes, n_obs_steps=2, num_keypoints=3))
    assert head.cond_dim == 2 * (6 + 3 + 6)
    assert all(p.requires_grad for p in head.parameters())  # the policy trains it
    obs = {k: torch.rand(4, 2, *s) for k, s in shapes.items()}
    cond = head(obs)
    kp = {}
    for k in ("agentview_featmap", "wrist_featmap"):  # the SpatialSoftmax of the same weights
        ss = SpatialSoftmax(8, 3)
        with torch.no_grad():
            ss.heatmaps.weight.copy_(head.heatmaps[k].weight[:, :, None, None])
            ss.heatmaps.bias.copy_(head.heatmaps[k].bias)
        kp[k] = ss(obs[k].flatten(0, 1).permute(0, 3, 1, 2)).view(4, 2, 6)
    expected = torch.cat([kp["agentview_featmap"], obs["robot0_eef_pos"], kp["wrist_featmap"]],
                         dim=-1).flatten(1)
    torch.testing.assert_close(cond, expected)
    cond.sum().backward()  # gradients reach the read-out
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())
    again = make_encoder(json.loads(json.dumps(head.config)))
    again.load_state_dict(head.state_dict())
    assert torch.equal(again(obs), cond)
    with pytest.raises(ValueError, match="no '\\*_featmap' key"):
        KeypointHeadConfig({"robot0_eef_pos": (3,)})
    with pytest.raises(ValueError, match="agentview_featmap.*\\(h, w, C\\)"):
        KeypointHeadConfig({"agentview_featmap": (8, 5)})


def test_random_shift_is_a_crop_of_the_edge_padded_map():
    import torch.nn.functional as F

    from paper_repro.core.encoders import random_shift

    maps = torch.rand(64, 5, 7, 3, generator=torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    out = random_shift(maps, 2)
    padded = F.pad(maps.permute(0, 3, 1, 2), (2, 2, 2, 2), mode="replicate").permute(0, 2, 3, 1)
    seen = set()
    for n in range(len(maps)):  # each map is exactly one of the 25 crops of its padded map
        hits = [(oy, ox) for oy in range(5) for ox in range(5)
                if torch.equal(out[n], padded[n, oy:oy + 5, ox:ox + 7])]
        assert len(hits) == 1
        seen.add(hits[0])
    assert len(seen) > 15  # the offsets vary over the batch
    torch.manual_seed(0)
    assert torch.equal(random_shift(maps, 2), out)  # the global torch RNG decides
    assert torch.equal(random_shift(maps, 0), maps)


def test_keypoint_head_shift_moves_keypoints_in_training_only():
    from paper_repro.core.encoders import KeypointHead, KeypointHeadConfig

    shapes = {"agentview_featmap": (9, 9, 1)}
    head = KeypointHead(KeypointHeadConfig(shapes, n_obs_steps=1, num_keypoints=1, shift=1))
    with torch.no_grad():  # a sharp read-out of the one channel: the keypoint is the hot cell
        head.heatmaps["agentview_featmap"].weight.fill_(50.0)
        head.heatmaps["agentview_featmap"].bias.zero_()
    maps = torch.zeros(200, 1, 9, 9, 1)
    maps[:, :, 4, 4] = 1.0  # the hot cell at the centre: keypoint (0, 0)
    head.eval()
    torch.testing.assert_close(head({"agentview_featmap": maps}), torch.zeros(200, 2),
                               atol=1e-6, rtol=0)
    head.train()
    torch.manual_seed(1)
    kp = head({"agentview_featmap": maps})  # out[i, j] = maps[i + dy, j + dx]: moves by -d
    cell = 2.0 / 8  # grid spacing of linspace(-1, 1, 9)
    steps = torch.round(kp / cell)
    torch.testing.assert_close(kp, steps * cell, atol=1e-5, rtol=0)
    assert set(steps.flatten().tolist()) == {-1.0, 0.0, 1.0}
    with pytest.raises(ValueError, match="shift must be an int >= 0"):
        KeypointHeadConfig(shapes, shift=-1)


def test_frozen_encoder_is_the_head_on_the_trunk_maps():
    from paper_repro.core.data import feature_map_key
    from paper_repro.core.encoders import FrozenEncoder, FrozenEncoderConfig

    shapes = {"agentview_image": (20, 20, 3), "robot0_eef_pos": (3,), "wrist_image": (20, 20, 3)}
    enc = FrozenEncoder(FrozenEncoderConfig(shapes, n_obs_steps=2, net=TINY_KP,
                                            num_keypoints=2))
    enc.train()  # the trunk stays in eval mode and everything frozen
    assert not enc.net.training and not any(p.requires_grad for p in enc.parameters())
    assert enc.head.obs_shapes["wrist_featmap"] == (5, 5, 8) and enc.cond_dim == 2 * (4 + 3 + 4)
    with torch.no_grad():
        for p in enc.parameters():
            p.uniform_(-1.0, 1.0)
    obs = {k: torch.rand(4, 2, *s) for k, s in shapes.items()}
    cond = enc(obs)
    maps = {feature_map_key(k): enc.net.feature_maps(obs[k].flatten(0, 1)).permute(0, 2, 3, 1)
            .half().float().view(4, 2, 5, 5, 8) for k in ("agentview_image", "wrist_image")}
    expected = enc.head({"robot0_eef_pos": obs["robot0_eef_pos"], **maps})
    torch.testing.assert_close(cond, expected)
    again = make_encoder(json.loads(json.dumps(enc.config)))
    again.load_state_dict(enc.state_dict())
    assert torch.equal(again(obs), cond)
    with pytest.raises(ValueError, match="no '\\*_image' key"):
        FrozenEncoderConfig({"robot0_eef_pos": (3,)})

