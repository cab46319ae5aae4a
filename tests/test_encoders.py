"""Tests of paper_repro.encoders: shapes, crops in train vs eval, config round trips."""

import json

import pytest
import torch

from paper_repro.encoders import (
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
