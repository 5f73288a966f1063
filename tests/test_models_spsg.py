"""SuperPoint + SuperGlue: the definitions against the reference formulas, the converter on random checkpoints of
the reference releases' layout, and ONNX vs PyTorch parity (export environment only, like test_models_parity).

Run as ``.venv-export/bin/python -m pytest tests/test_models_spsg.py`` (``make test-export``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from export_support import export_tooling

from appliance.base.errors import LocatorError
from appliance.models.runtime import (
    SPSG_MODELS_DIR,
    OnnxSettings,
    SpsgOnnxSettings,
    load_models,
    read_manifest,
)

TOOLING = export_tooling("torch", "onnx", "onnxscript")
pytestmark = TOOLING.marks

if TOOLING.installed:
    import torch
    import torch.nn.functional as F

    from lab.models.convert import ConversionError, convert_checkpoints, superglue_state_dict
    from lab.models.definitions.superglue import SuperGlue, SuperGlueConfig, attention, log_optimal_transport
    from lab.models.definitions.superpoint import SuperPoint, sample_descriptors, simple_nms
    from lab.models.export import export_spsg, load_networks


def _reference_superpoint(widths: tuple[int, ...] = (64, 64, 128, 128), c5: int = 256, dim: int = 256) -> dict:
    """A random state dict with the key names and shapes of Magic Leap's superpoint_v1.pth (written from
    the reference code's layer list, not from our module)."""
    c1, c2, c3, c4 = widths
    shapes = {
        "conv1a": (c1, 1), "conv1b": (c1, c1), "conv2a": (c2, c1), "conv2b": (c2, c2), "conv3a": (c3, c2),
        "conv3b": (c3, c3), "conv4a": (c4, c3), "conv4b": (c4, c4), "convPa": (c5, c4), "convDa": (c5, c4),
    }  # fmt: skip
    g = torch.Generator().manual_seed(1)
    sd: dict[str, Any] = {}
    for name, (o, i) in shapes.items():
        sd[f"{name}.weight"] = torch.randn(o, i, 3, 3, generator=g) * (2.0 / (9 * i)) ** 0.5
        sd[f"{name}.bias"] = torch.zeros(o)
    sd["convPb.weight"] = torch.randn(65, c5, 1, 1, generator=g) * 0.05
    sd["convPb.bias"] = torch.zeros(65)
    sd["convDb.weight"] = torch.randn(dim, c5, 1, 1, generator=g) * 0.05
    sd["convDb.bias"] = torch.zeros(dim)
    return sd


def _reference_superglue(dim: int = 256, layers: int = 18, enc: tuple[int, ...] = (32, 64, 128, 256)) -> dict:
    """A random state dict with the key names and shapes of superglue_outdoor.pth (MLP: Conv1d, BN, ReLU ...)."""
    g = torch.Generator().manual_seed(2)
    sd: dict[str, Any] = {}

    def conv(key: str, o: int, i: int) -> None:
        sd[f"{key}.weight"] = torch.randn(o, i, 1, generator=g) / i**0.5
        sd[f"{key}.bias"] = torch.randn(o, generator=g) * 0.01

    def bn(key: str, c: int) -> None:
        sd[f"{key}.weight"], sd[f"{key}.bias"] = torch.ones(c), torch.zeros(c)
        sd[f"{key}.running_mean"], sd[f"{key}.running_var"] = torch.zeros(c), torch.ones(c)
        sd[f"{key}.num_batches_tracked"] = torch.tensor(0)

    chans = [3, *enc, dim]
    for n in range(1, len(chans)):
        conv(f"kenc.encoder.{3 * (n - 1)}", chans[n], chans[n - 1])
        if n < len(chans) - 1:
            bn(f"kenc.encoder.{3 * (n - 1) + 1}", chans[n])
    for i in range(layers):
        conv(f"gnn.layers.{i}.attn.merge", dim, dim)
        for j in range(3):
            conv(f"gnn.layers.{i}.attn.proj.{j}", dim, dim)
        conv(f"gnn.layers.{i}.mlp.0", 2 * dim, 2 * dim)
        bn(f"gnn.layers.{i}.mlp.1", 2 * dim)
        conv(f"gnn.layers.{i}.mlp.3", dim, 2 * dim)
    conv("final_proj", dim, dim)
    sd["bin_score"] = torch.tensor(1.0)
    return sd


def test_attention_is_the_reference_einsum_with_its_head_split() -> None:
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 16, 4, n, generator=g) for n in (7, 9, 9))  # (B, d, heads, N)
    scores = torch.einsum("bdhn,bdhm->bhnm", q, k) / 16**0.5
    ref = torch.einsum("bhnm,bdhm->bdhn", torch.softmax(scores, dim=-1), v)
    assert torch.allclose(attention(q, k, v), ref, atol=1e-6)


def test_sinkhorn_gives_a_doubly_stochastic_assignment_with_dustbins() -> None:
    g = torch.Generator().manual_seed(0)
    m, n = 6, 9
    z = log_optimal_transport(torch.randn(1, m, n, generator=g) * 3, torch.tensor(1.0), iters=200)
    p = z.exp()  # scaled by M + N: real rows and columns sum to 1, the dustbins to the other side's count
    assert torch.allclose(p[0, :m].sum(-1), torch.ones(m), atol=1e-4)
    assert torch.allclose(p[0, :, :n].sum(-2), torch.ones(n), atol=1e-4)
    # The dustbin row takes the mass of the N columns, the dustbin column that of the M rows.
    assert p[0, m].sum() == pytest.approx(n, rel=1e-3) and p[0, :, n].sum() == pytest.approx(m, rel=1e-3)


def test_descriptor_sampling_equals_the_reference_grid_sample() -> None:
    g = torch.Generator().manual_seed(0)
    desc = torch.randn(1, 5, 12, 16, generator=g)
    kx = torch.tensor([[0.0, 7.0, 64.3, 127.0, 100.5]])
    ky = torch.tensor([[0.0, 3.0, 40.7, 95.0, 17.2]])
    s, (h, w) = 8, desc.shape[-2:]
    kp = torch.stack([kx, ky], -1) - s / 2 + 0.5
    kp = kp / torch.tensor([w * s - s / 2 - 0.5, h * s - s / 2 - 0.5]) * 2 - 1
    ref = F.grid_sample(desc, kp.view(1, 1, -1, 2), mode="bilinear", align_corners=True)[:, :, 0].transpose(1, 2)
    assert torch.allclose(sample_descriptors(desc, kx, ky), ref, atol=1e-5)


def test_nms_keeps_the_peak_and_suppresses_its_neighbourhood() -> None:
    s = torch.zeros(1, 1, 20, 20)
    s[0, 0, 5, 5], s[0, 0, 6, 7], s[0, 0, 15, 15] = 0.9, 0.5, 0.3  # (6, 7) is within radius 4 of (5, 5)
    out = simple_nms(s, 4)
    assert {tuple(p) for p in torch.nonzero(out[0, 0]).tolist()} == {(5, 5), (15, 15)}


def test_converter_reads_the_reference_layout_and_infers_the_configuration(tmp_path: Path) -> None:
    sp_path, sg_path = tmp_path / "superpoint_v1.pth", tmp_path / "superglue_outdoor.pth"
    torch.save({f"module.{k}": v for k, v in _reference_superpoint().items()}, sp_path)  # DataParallel prefix
    torch.save({f"superglue.{k}": v for k, v in _reference_superglue(layers=4).items()}, sg_path)  # Matching wrapper
    sp, sg = convert_checkpoints(sp_path, sg_path, tmp_path / "ckpt")
    sp_ck, sg_ck = torch.load(sp, weights_only=True), torch.load(sg, weights_only=True)
    assert sp_ck["config"]["widths"] == [64, 64, 128, 128] and sp_ck["config"]["descriptor_dim"] == 256
    assert sg_ck["config"]["gnn_layers"] == 2 and sg_ck["config"]["keypoint_encoder"] == [32, 64, 128, 256]
    assert sg_ck["recipe"]["converted_from"] == "superglue_outdoor.pth"
    # The converted weights are the given ones, tensor for tensor.
    assert torch.equal(sp_ck["state_dict"]["convDb.weight"], _reference_superpoint()["convDb.weight"])
    assert torch.equal(
        sg_ck["state_dict"]["gnn.layers.3.mlp.3.weight"], _reference_superglue(layers=4)["gnn.layers.3.mlp.3.weight"]
    )

    # And they export: ONNX Runtime agrees with PyTorch (checked inside), the runtime loads them by role.
    out = tmp_path / "models"
    manifest = export_spsg(sp, sg, out, top_k=256, sinkhorn_iterations=10, progress=lambda _m: None)
    assert manifest["models"]["superpoint"]["export"]["check"]["min_descriptor_cos"] >= 0.999
    assert manifest["models"]["superglue"]["export"]["check"]["mutual_index_agreement"] >= 0.98
    with pytest.raises(
        LocatorError, match=r"fallback_matcher: .*no matcher model 'lighterglue'; valid matchers: superglue"
    ):
        load_models(
            out, OnnxSettings(matcher="superglue", top_k_recognition=256, top_k_sorting=256)
        )  # fallback: LighterGlue
    models = load_models(
        out, OnnxSettings(matcher="superglue", fallback_matcher="", top_k_recognition=256, top_k_sorting=256)
    )
    assert models.matcher.takes_scores and models.matcher.descriptor_dim == 256
    img = (np.random.default_rng(0).random((240, 320)) * 255).astype(np.uint8)
    f = models.extractor.extract(img, top_k=200)
    assert 0 < len(f) <= 200 and f.descriptors.shape[1] == 256


def test_converter_names_what_is_wrong(tmp_path: Path) -> None:
    sd = _reference_superglue(layers=2)
    del sd["gnn.layers.1.attn.proj.2.bias"]
    with pytest.raises(ConversionError, match=r"missing gnn\.layers\.1\.attn\.proj\.2\.bias"):
        superglue_state_dict(sd, "x.pth")
    sd = _reference_superglue(layers=2)
    sd["final_proj.bias"] = torch.zeros(7)
    with pytest.raises(ConversionError, match=r"final_proj\.bias has shape \(7,\)"):
        superglue_state_dict(sd, "x.pth")
    bad_sp, good_sg = tmp_path / "xfeat.pt", tmp_path / "sg.pth"
    torch.save({"net.weight": torch.zeros(3)}, bad_sp)
    torch.save(_reference_superglue(layers=2), good_sg)
    with pytest.raises(ConversionError, match=r"xfeat\.pt: not a SuperPoint state dict"):
        convert_checkpoints(bad_sp, good_sg, tmp_path / "o")
    torch.save(_reference_superpoint(dim=128), bad_sp)  # 128-D descriptors for a 256-D SuperGlue
    with pytest.raises(ConversionError, match="takes 256-D descriptors"):
        convert_checkpoints(bad_sp, good_sg, tmp_path / "o")


def test_reference_layout_loads_strictly_into_our_modules() -> None:
    SuperPoint().load_state_dict(_reference_superpoint(), strict=True)
    SuperGlue(SuperGlueConfig(gnn_layers=9)).load_state_dict(_reference_superglue(layers=18), strict=True)


@pytest.mark.skipif(not (SPSG_MODELS_DIR / "manifest.json").is_file(), reason="no shipped SuperPoint+SuperGlue")
def test_shipped_onnx_files_match_their_checkpoints() -> None:
    import skimage.data

    manifest = read_manifest(SPSG_MODELS_DIR)
    ckpts = SPSG_MODELS_DIR / "training"
    sp_entry = manifest["models"]["superpoint"]
    extractor, glue, _, _ = load_networks(
        ckpts / "superpoint.pt",
        ckpts / "superglue.pt",
        top_k=sp_entry["export"]["top_k"],
        sinkhorn_iterations=manifest["models"]["superglue"]["export"]["architecture"]["sinkhorn_iterations"],
    )
    # The backend's own settings (threshold 0.05): the imssp defaults' lower threshold lets in more weak ones.
    models = load_models(SPSG_MODELS_DIR, SpsgOnnxSettings())
    cam = skimage.data.camera()
    img, img1 = cam[:384, :448], cam[10:394, 20:468]  # the second shifted by (20, 10) px
    feats = []
    for im in (img, img1):
        with torch.no_grad():
            k, s, d = (t.numpy()[0] for t in extractor(torch.from_numpy(im[None, None].astype(np.float32) / 255)))
        f = models.extractor.extract(im, top_k=sp_entry["export"]["top_k"])
        v = s > 0
        assert len(f) == int(v.sum()) > 50
        # Same keypoints (near-equal scores may order differently), same descriptors.
        ref = {tuple(p): i for i, p in enumerate(np.round(k[v], 2).tolist())}
        got = {tuple(p): i for i, p in enumerate(np.round(f.keypoints, 2).tolist())}
        common = set(ref) & set(got)
        assert len(common) >= 0.99 * len(ref)
        ia, ib = [ref[c] for c in common], [got[c] for c in common]
        assert float((f.descriptors[ib] * d[v][ia]).sum(-1).min()) > 0.999
        feats.append(f)
    f0, f1 = feats
    m = models.matcher.match_features(f0, f1)
    args = [
        f0.keypoints[None], f1.keypoints[None], f0.descriptors[None], f1.descriptors[None],
        np.array([f0.image_size], np.float32), np.array([f1.image_size], np.float32), f0.scores[None], f1.scores[None],
    ]  # fmt: skip
    with torch.no_grad():
        tm, ts = (t.numpy()[0] for t in glue(*(torch.from_numpy(np.ascontiguousarray(a)) for a in args)))
    th = models.matcher.threshold
    ref = {(i, int(j)) for i, j in enumerate(tm) if j >= 0 and ts[i] > th}
    assert {tuple(p) for p in m.matches.tolist()} == ref and len(ref) > 20
    # The trained networks find the shift: most matches are right to 3 px.
    err = np.linalg.norm(f0.keypoints[m.matches[:, 0]] - (f1.keypoints[m.matches[:, 1]] + [20, 10]), axis=1)
    assert np.mean(err < 3) > 0.8


def test_batch_norm_folds_into_the_release_layout() -> None:
    from lab.models.definitions.superpoint import PRESETS

    torch.manual_seed(0)
    net = SuperPoint(PRESETS["small"], batch_norm=True).eval()
    assert net.bn is not None
    for bn in net.bn.values():  # statistics and affine parameters away from the identity
        bn.running_mean.uniform_(-0.5, 0.5)
        bn.running_var.uniform_(0.5, 2.0)
        bn.weight.data.uniform_(0.5, 1.5)
        bn.bias.data.uniform_(-0.2, 0.2)
    folded = net.folded()
    assert folded.bn is None and folded.state_dict().keys() == SuperPoint(PRESETS["small"]).state_dict().keys()
    x = torch.rand(2, 1, 64, 80)
    for a, b in zip(net(x), folded(x), strict=True):
        assert torch.allclose(a, b, atol=1e-5)
