"""DINOv2: mapdb's torch ViT against Hugging Face transformers' Dinov2Model, weight files, backbone.

transformers is a test-only dependency: the module is skipped without it. All weights are random.
"""

from __future__ import annotations

import sys

import pytest
import torch
import torch.nn.functional as F

from mapdb.errors import InputError, WeightsError
from mapdb.models import dinov2, load_model, pooling

transformers = pytest.importorskip("transformers")

TOL = 1e-4
VITS14 = dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, image_size=518,
              patch_size=14, mlp_ratio=4, layer_norm_eps=1e-6)
VITB14 = dict(VITS14, hidden_size=768, num_attention_heads=12)


def _randomise(model: torch.nn.Module, seed: int) -> None:
    """Give every parameter a distinct random value, so a swapped or mis-sliced key shows up
    (default init has LayerNorms at 1/0 and LayerScales at 1, which would hide norm1/norm2 or
    ls1/ls2 swaps)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            r = torch.randn(p.shape, generator=g)
            if name.endswith("lambda1"):
                p.copy_(0.2 + 0.8 * torch.rand(p.shape, generator=g))
            elif ("norm" in name) and name.endswith("weight"):
                p.copy_(1 + 0.2 * r)
            elif name.endswith("bias"):
                p.copy_(0.1 * r)
            elif "embeddings" in name and "projection" not in name:
                p.copy_(0.5 * r)  # cls, mask, position embeddings
            else:
                p.copy_(r / p[0].numel() ** 0.5)  # fan-in scaled weights keep activations O(1)


@pytest.fixture(scope="module")
def hf_vits():
    torch.manual_seed(0)
    # eager attention: the reference then computes softmax(QK^T)V itself, not with our SDPA kernel
    config = transformers.Dinov2Config(**VITS14, attn_implementation="eager")
    model = transformers.Dinov2Model(config).eval()
    _randomise(model, 1)
    return model


@pytest.fixture(scope="module")
def official_sd(hf_vits):
    return dinov2.convert_hf_state_dict(hf_vits.state_dict())


def _vit(sd, **kw) -> dinov2.DinoVisionTransformer:
    vit = dinov2.DinoVisionTransformer(**dinov2.ARCHS["vits14"], **kw).eval()
    dinov2.load_into(vit, sd, "converted")
    return vit


def _max_diffs(hf, vit, x):
    with torch.no_grad():
        ref = hf(pixel_values=x).last_hidden_state
        out = vit.forward_features(x)
    b, h, w, d = out["patch"].shape
    assert (b, h * w + 1, d) == tuple(ref.shape)
    return ((out["cls"] - ref[:, 0]).abs().max().item(),
            (out["patch"].reshape(b, h * w, d) - ref[:, 1:]).abs().max().item())


def test_vits14_matches_transformers_on_native_grid(hf_vits, official_sd):
    # 518 px = the 37 x 37 grid of the position embeddings: no interpolation on either side
    vit = _vit(official_sd)
    x = torch.randn(1, 3, 518, 518, generator=torch.Generator().manual_seed(2))
    d_cls, d_patch = _max_diffs(hf_vits, vit, x)
    print(f"vits14 518px max abs diff: cls {d_cls:.2e} patch {d_patch:.2e}")
    assert d_cls < TOL and d_patch < TOL


def test_vits14_matches_transformers_with_interpolated_pos_embed(hf_vits, official_sd):
    # transformers interpolates to an output size, i.e. the official code with offset 0
    x = torch.randn(2, 3, 224, 266, generator=torch.Generator().manual_seed(3))  # 16 x 19 grid
    d_cls, d_patch = _max_diffs(hf_vits, _vit(official_sd, interpolate_offset=0.0), x)
    print(f"vits14 224x266 (offset 0) max abs diff: cls {d_cls:.2e} patch {d_patch:.2e}")
    assert d_cls < TOL and d_patch < TOL
    # the official default (scale factors with the +0.1 offset) is a different, nearby resampling
    pos = official_sd["pos_embed"]
    a = dinov2.interpolate_pos_embed(pos, 16, 19, offset=0.1)
    b = dinov2.interpolate_pos_embed(pos, 16, 19, offset=0.0)
    assert a.shape == b.shape == (1, 1 + 16 * 19, 384)
    assert torch.equal(a[:, 0], pos[:, 0])
    assert 1e-4 < (a - b).abs().max() < (pos.abs().max())


def test_hub_and_official_files_load_strictly(hf_vits, official_sd, tmp_path, monkeypatch):
    from safetensors.torch import save_file

    def same(model):
        got = model.vit.state_dict()
        assert got.keys() == official_sd.keys()
        assert all(torch.equal(got[k], official_sd[k]) for k in got)

    hub_dir = tmp_path / "hub"
    hf_vits.save_pretrained(hub_dir)  # writes the hub key layout (attention.attention.query, ...)
    same(dinov2.load("vits14", weights=hub_dir / "model.safetensors"))
    (tmp_path / "renamed.bin").symlink_to(hub_dir / "model.safetensors")  # found by its header
    same(dinov2.load("vits14", weights=tmp_path / "renamed.bin"))

    prefixed = {"dinov2." + k: v.contiguous() for k, v in hf_vits.state_dict().items()}
    prefixed["classifier.weight"] = torch.zeros(10, 768)  # an image-classification checkpoint
    save_file(prefixed, str(tmp_path / "cls.safetensors"))
    same(dinov2.load("vits14", weights=tmp_path / "cls.safetensors"))

    torch.save(official_sd, tmp_path / "dinov2_vits14_pretrain.pth")
    same(dinov2.load("vits14", weights=tmp_path / "dinov2_vits14_pretrain.pth"))
    monkeypatch.setenv("MAPDB_WEIGHTS", str(tmp_path))  # found there by its registry file name
    same(load_model("dinov2", arch="vits14"))

    teacher = {"teacher": {**{"backbone." + k: v for k, v in official_sd.items()},
                           "dino_head.last_layer.weight": torch.zeros(4, 4)}}
    torch.save(teacher, tmp_path / "teacher_checkpoint.pth")
    same(dinov2.load("vits14", weights=tmp_path / "teacher_checkpoint.pth"))
    torch.save({"model": official_sd}, tmp_path / "wrapped.pt")
    same(dinov2.load("vits14", weights=tmp_path / "wrapped.pt"))


def test_missing_and_mismatched_weights(official_sd, tmp_path, monkeypatch):
    monkeypatch.delenv("MAPDB_WEIGHTS", raising=False)
    with pytest.raises(WeightsError, match=r"nope\.pth.*not found.*--weights"):
        dinov2.load("vits14", weights=tmp_path / "nope.pth")
    with pytest.raises(WeightsError, match=r"dinov2_vitb14_pretrain\.pth.*facebook/dinov2-base"):
        dinov2.load("vitb14")

    partial = dict(official_sd)
    del partial["blocks.3.ls2.gamma"]
    partial["head.weight"] = torch.zeros(3)
    torch.save(partial, tmp_path / "partial.pth")
    with pytest.raises(WeightsError, match=r"partial\.pth.*blocks\.3\.ls2\.gamma.*head\.weight"):
        dinov2.load("vits14", weights=tmp_path / "partial.pth")

    bigger = {k: torch.zeros(*v.shape[:-1], 768) if k == "cls_token" else v
              for k, v in official_sd.items()}
    torch.save(bigger, tmp_path / "b.pth")
    with pytest.raises(WeightsError, match=r"b\.pth.*cls_token.*vitb14"):
        dinov2.load("vits14", weights=tmp_path / "b.pth")

    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match=r"junk\.pth"):
        dinov2.load("vits14", weights=tmp_path / "junk.pth")
    torch.save({"cls_token": 3}, tmp_path / "odd.pth")
    with pytest.raises(WeightsError, match=r"odd\.pth.*not a tensor"):
        dinov2.load("vits14", weights=tmp_path / "odd.pth")


def test_safetensors_missing_says_how_to_install(tmp_path, monkeypatch):
    (tmp_path / "m.safetensors").write_bytes(b"\x02\x00\x00\x00\x00\x00\x00\x00{}")
    monkeypatch.setitem(sys.modules, "safetensors", None)
    monkeypatch.setitem(sys.modules, "safetensors.torch", None)
    with pytest.raises(WeightsError, match="pip install safetensors"):
        dinov2.load_state_dict_file(tmp_path / "m.safetensors")


def test_vitb14_layout_equals_converted_transformers_layout():
    with torch.device("meta"):  # shapes only: no 86M-parameter allocation
        hf = transformers.Dinov2Model(transformers.Dinov2Config(**VITB14))
        ours = dinov2.DinoVisionTransformer(**dinov2.ARCHS["vitb14"])
    conv = dinov2.convert_hf_state_dict(hf.state_dict())
    want = {k: tuple(v.shape) for k, v in ours.state_dict().items()}
    assert {k: tuple(v.shape) for k, v in conv.items()} == want
    assert want["pos_embed"] == (1, 1 + 37 * 37, 768)
    assert want["blocks.11.attn.qkv.weight"] == (3 * 768, 768)
    assert want["mask_token"] == (1, 768)


def test_backbone_extract_contract():
    torch.manual_seed(0)
    model = dinov2.load("vits14", pretrained=False)
    assert (model.global_dim, model.dense_dim, model.dense_stride, model.name) == \
        (768, 384, 16, "dinov2_vits14")
    assert not model.training
    images = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(4))
    out = model.extract(images)
    assert out["global"].shape == (2, 768) and out["dense"].shape == (2, 384, 4, 6)
    assert torch.allclose(out["global"].norm(dim=1), torch.ones(2), atol=1e-5)
    assert torch.allclose(out["dense"].norm(dim=1), torch.ones(2, 4, 6), atol=1e-5)
    # GeM and CLS halves carry equal weight
    halves = out["global"].reshape(2, 2, 384).norm(dim=-1)
    assert torch.allclose(halves, torch.full((2, 2), 2 ** -0.5), atol=1e-5)
    # batching does not change a row; different images give different descriptors
    one = model.extract(images[1:])
    assert (one["global"] - out["global"][1:]).abs().max() < 1e-5
    assert (one["dense"] - out["dense"][1:]).abs().max() < 1e-5
    assert (out["global"][0] @ out["global"][1]) < 0.9999
    # the 14-px patch grid is the 16-px cell grid: dense = normalised tokens of the resized image
    x = F.interpolate(images, size=(56, 84), mode="bilinear", align_corners=False, antialias=True)
    x = (x - torch.tensor(dinov2.IMAGENET_MEAN).view(1, 3, 1, 1)) / \
        torch.tensor(dinov2.IMAGENET_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        patch = model.vit.forward_features(x)["patch"]
    assert torch.allclose(out["dense"], F.normalize(patch, dim=-1).permute(0, 3, 1, 2), atol=1e-5)
    with pytest.raises(InputError):
        model.extract(torch.rand(1, 3, 8, 64))
    with pytest.raises(InputError):
        dinov2.load("vitz14", pretrained=False)


def test_signed_gem():
    x = torch.rand(3, 50, 8) + 0.01
    usual = x.pow(3).mean(dim=1).pow(1 / 3)
    assert torch.allclose(pooling.gem(x, 3.0, dim=1, signed=True), usual, atol=1e-6)
    assert torch.allclose(pooling.gem(-x, 3.0, dim=1, signed=True), -usual, atol=1e-6)
    const = torch.full((1, 7, 4), -0.5)
    assert torch.allclose(pooling.gem(const, dim=1, signed=True), torch.full((1, 4), -0.5), atol=1e-6)
    # large magnitudes dominate: one big negative value beats many small positive ones
    mixed = torch.cat([torch.full((1, 19, 1), 0.1), torch.full((1, 1, 1), -1.0)], dim=1)
    assert pooling.gem(mixed, dim=1, signed=True).item() < 0 < mixed.mean().item()
