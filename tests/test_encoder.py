import numpy as np
import pytest
import torch
from torch import nn

from bitnav.errors import InputError
from bitnav.models import ARCHS, EncoderConfig, TrajectoryEncoder
from bitnav.models.backbones import reverse_within_length
from bitnav.models.encoder import count_parameters


def _batch(rng, B=7, F=7, lo=3, hi=40):
    lengths = torch.tensor(rng.integers(lo, hi, size=B))
    x = torch.zeros(B, int(lengths.max()), F)
    for b, n in enumerate(lengths):
        x[b, :n] = torch.tensor(rng.normal(size=(int(n), F)), dtype=torch.float32)
    return x, lengths


def test_parameter_counts_are_reported_exactly():
    m = TrajectoryEncoder(EncoderConfig())
    # 2 layers x 2 directions: 3 gates x (in*256 + 256*256 + 2*256), in = 7 then 512
    assert count_parameters(m.backbone) == 1_589_760
    assert count_parameters(m.head) == 164_224  # 512*256+256 + 256*128+128
    assert count_parameters(m.backbone.to_torch_gru()) == 1_589_760


def test_bigru_matches_packed_bidirectional_gru():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    m = TrajectoryEncoder(EncoderConfig()).eval()
    x, lengths = _batch(rng)
    ref = m.backbone.to_torch_gru()
    packed = nn.utils.rnn.pack_padded_sequence(x, lengths, batch_first=True, enforce_sorted=False)
    out, _ = ref(packed)
    out, _ = nn.utils.rnn.pad_packed_sequence(out, batch_first=True, total_length=x.shape[1])
    with torch.no_grad():
        ours = m.backbone(x, lengths)
    mask = torch.arange(x.shape[1])[None] < lengths[:, None]
    assert (ours - out)[mask].abs().max() < 1e-5


@pytest.mark.parametrize("arch", ARCHS)
def test_padding_never_changes_an_embedding(arch):
    torch.manual_seed(1)
    rng = np.random.default_rng(1)
    m = TrajectoryEncoder(EncoderConfig(arch=arch)).eval()
    x, lengths = _batch(rng)
    with torch.no_grad():
        batch_z = m(x, lengths).z
        for b in range(len(lengths)):
            alone = m(x[b:b + 1, :lengths[b]], lengths[b:b + 1]).z
            assert (alone - batch_z[b]).abs().max() < 1e-5
        # more padding, garbage in it: same result
        x2 = torch.cat([x, torch.randn(x.shape[0], 9, x.shape[2]) * 100], dim=1)
        mask = torch.arange(x2.shape[1])[None] >= lengths[:, None]
        x2[mask] = 1e3
        assert (m(x2, lengths).z - batch_z).abs().max() < 1e-5


def test_outputs_are_normalised_and_shaped():
    m = TrajectoryEncoder(EncoderConfig()).eval()
    z = m.embed_actions([[1, 2, 1, 0], [3, 3, 1, 1, 1, 0], [1]])
    assert z.shape == (3, 128) and np.allclose(np.linalg.norm(z, axis=1), 1, atol=1e-5)
    assert m.embed_actions([[1, 2]], output="pooled").shape == (1, 512)
    assert m.embed_actions([[1, 2]], output="hidden").shape == (1, 256)


def test_reverse_within_length_is_an_involution():
    x = torch.arange(2 * 5).float().view(2, 5, 1)
    lengths = torch.tensor([3, 5])
    r = reverse_within_length(x, lengths)
    assert r[0, :, 0].tolist() == [2, 1, 0, 3, 4] and r[1, :, 0].tolist() == [9, 8, 7, 6, 5]
    assert torch.equal(reverse_within_length(r, lengths), x)


def test_save_and_load_round_trip(tmp_path):
    m = TrajectoryEncoder(EncoderConfig(arch="gru", feature_set="5d"))
    m.save_pretrained(tmp_path / "enc")
    m2 = TrajectoryEncoder.from_pretrained(tmp_path / "enc")
    assert m2.config == m.config
    a = [[1, 2, 1, 3, 0]]
    np.testing.assert_array_equal(m.embed_actions(a), m2.embed_actions(a))


def test_mismatched_checkpoint_is_a_clear_error(tmp_path):
    import json
    m = TrajectoryEncoder(EncoderConfig())
    m.save_pretrained(tmp_path / "enc")
    meta = json.loads((tmp_path / "enc" / "config.json").read_text())
    meta["encoder"]["hidden_size"] = 128
    (tmp_path / "enc" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="weights do not match config.json"):
        TrajectoryEncoder.from_pretrained(tmp_path / "enc")
    with pytest.raises(InputError, match="checkpoint not found"):
        TrajectoryEncoder.from_pretrained(tmp_path / "nothing")


def test_wrong_feature_width_is_rejected():
    m = TrajectoryEncoder(EncoderConfig(feature_set="7d"))
    with pytest.raises(InputError, match="feature set"):
        m(torch.zeros(2, 5, 5), torch.tensor([5, 5]))


@pytest.mark.parametrize("arch,pooling", [("gru", "mean"), ("lstm", "mean"), ("bigru", "mean"), ("gru", "mean_last"),
                                          ("bigru", "mean_ends")])
def test_prefix_embeddings_equal_encoding_each_prefix(arch, pooling):
    torch.manual_seed(0)
    enc = TrajectoryEncoder(EncoderConfig(arch=arch, hidden_size=16, head_hidden=16, embed_dim=8, pooling=pooling))
    actions = np.random.default_rng(1).integers(0, 4, size=23)
    for output in ("z", "pooled"):
        got = enc.prefix_embeddings(actions, output)
        ref = np.stack([enc.embed_actions([actions[:t]], output=output)[0] for t in range(1, 24)])
        np.testing.assert_allclose(got, ref, atol=1e-5)


def test_mean_last_pooling_is_the_mean_and_the_last_valid_output():
    """Against nn.GRU run on each unpadded row alone: [mean over steps; output at the last step]."""
    torch.manual_seed(0)
    enc = TrajectoryEncoder(EncoderConfig(arch="gru", hidden_size=8, head_hidden=8, embed_dim=4, pooling="mean_last"))
    trajs = [np.random.default_rng(i).integers(0, 4, size=n) for i, n in enumerate((5, 17, 1, 9))]
    x, lengths = enc.featurize(trajs)
    with torch.no_grad():
        pooled = enc(x, lengths).pooled
        for i, n in enumerate(lengths.tolist()):
            h, _ = enc.backbone.rnn(x[i:i + 1, :n])
            torch.testing.assert_close(pooled[i], torch.cat([h[0].mean(0), h[0, -1]]), atol=1e-6, rtol=0)
    assert pooled.shape == (4, 16) and enc.config.output_dim("pooled") == 16


def test_mean_last_pooling_is_refused_for_the_bidirectional_encoder():
    with pytest.raises(InputError, match="causal encoders"):
        EncoderConfig(arch="bigru", pooling="mean_last")
    with pytest.raises(InputError, match="mean_ends is for the bigru"):
        EncoderConfig(arch="gru", pooling="mean_ends")


def test_mean_ends_pooling_is_the_mean_and_each_direction_where_it_has_seen_the_whole_path():
    """Against a bidirectional nn.GRU run on each unpadded row alone, with the Bi-GRU's
    weights: [mean over steps; forward output at the last step; backward output at the first].
    The two end outputs are the final hidden states nn.GRU returns for each direction."""
    torch.manual_seed(0)
    enc = TrajectoryEncoder(EncoderConfig(arch="bigru", hidden_size=8, head_hidden=8, embed_dim=4, pooling="mean_ends"))
    ref = enc.backbone.to_torch_gru()
    trajs = [np.random.default_rng(i).integers(0, 4, size=n) for i, n in enumerate((5, 17, 1, 9))]
    x, lengths = enc.featurize(trajs)
    with torch.no_grad():
        pooled = enc(x, lengths).pooled
        for i, n in enumerate(lengths.tolist()):
            h, h_n = ref(x[i:i + 1, :n])  # h_n: (layers * 2, 1, 8), the last layer's forward then backward
            want = torch.cat([h[0].mean(0), h_n[-2, 0], h_n[-1, 0]])
            torch.testing.assert_close(pooled[i], want, atol=1e-5, rtol=0)
    assert pooled.shape == (4, 32) and enc.config.output_dim("pooled") == 32


def test_heading_slot_is_a_second_sphere_of_radius_s_inside_the_unit_z():
    """With ``heading_dims`` z = [sqrt(1 - s^2) u/|u|, s v/|v|], v from h-bar by its own
    two layers: checked against the head's weights applied by hand, and the cosine of two z
    is (1 - s^2) cos(u) + s^2 cos(v)."""
    torch.manual_seed(3)
    s = 0.2
    m = TrajectoryEncoder(EncoderConfig(arch="gru", hidden_size=16, head_hidden=16, embed_dim=8,
                                        heading_dims=4, heading_scale=s)).eval()
    acts = [[1, 2, 1, 3, 0], [3, 3, 1, 1, 1, 2, 0]]
    z = m.embed_actions(acts)
    pooled = torch.as_tensor(m.embed_actions(acts, output="pooled"))
    with torch.no_grad():
        hidden = torch.relu(pooled @ m.head.fc1.weight.T + m.head.fc1.bias)
        u = (hidden @ m.head.fc2.weight.T + m.head.fc2.bias).numpy()
        slot_hidden = torch.relu(pooled @ m.head.fc3.weight.T + m.head.fc3.bias)
        v = (slot_hidden @ m.head.fc4.weight.T + m.head.fc4.bias).numpy()
    unit = lambda a: a / np.linalg.norm(a, axis=1, keepdims=True)  # noqa: E731
    np.testing.assert_allclose(z, np.hstack([np.sqrt(1 - s * s) * unit(u), s * unit(v)]), atol=1e-6)
    assert z.shape == (2, 12) and np.allclose(np.linalg.norm(z, axis=1), 1, atol=1e-6)
    want = (1 - s * s) * (unit(u)[0] @ unit(u)[1]) + s * s * (unit(v)[0] @ unit(v)[1])
    assert abs(float(z[0] @ z[1]) - want) < 1e-6
    np.testing.assert_allclose(m.heading_slot(torch.as_tensor(z)).numpy(), unit(v), atol=1e-6)
    assert m.embed_actions(acts, output="u").shape == (2, 12)


def test_heading_slot_never_sends_gradient_into_the_memory():
    """A loss on the slot alone trains W_3, W_4 and nothing under them (the stop-gradient)."""
    torch.manual_seed(0)
    m = TrajectoryEncoder(EncoderConfig(arch="gru", hidden_size=16, head_hidden=16, embed_dim=8, heading_dims=4))
    x, lengths = m.featurize([[1, 2, 1, 3, 0], [3, 1, 0]])
    m.heading_slot(m(x, lengths).z).sum().backward()
    trained = {n for n, p in m.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert trained == {"head.fc3.weight", "head.fc3.bias", "head.fc4.weight", "head.fc4.bias"}


def test_a_heading_input_slot_reads_only_the_last_rows_heading():
    """``slot_input: heading``: v = W_4 sigma(W_3 [sin theta_T, cos theta_T] + b_3) + b_4 of the
    last valid feature row, by hand; two paths that end facing the same way share the slot
    whatever else they did; a loss on the slot trains only W_3 and W_4."""
    torch.manual_seed(4)
    m = TrajectoryEncoder(EncoderConfig(arch="gru", hidden_size=16, head_hidden=16, embed_dim=8, heading_dims=4,
                                        slot_input="heading")).eval()
    acts = [[1, 2, 1, 2, 1, 0], [2, 2, 1, 1, 1, 3, 2, 1], [1, 1, 1, 3, 3, 3, 3]]  # end headings +30, +30, -60 degrees
    z = m.embed_actions(acts)
    theta = np.radians([30.0, 30.0, -60.0])
    inp = torch.tensor(np.column_stack([np.sin(theta), np.cos(theta)]), dtype=torch.float32)
    with torch.no_grad():
        v = (torch.relu(inp @ m.head.fc3.weight.T + m.head.fc3.bias) @ m.head.fc4.weight.T + m.head.fc4.bias).numpy()
    np.testing.assert_allclose(m.heading_slot(torch.as_tensor(z)).numpy(), v / np.linalg.norm(v, axis=1, keepdims=True),
                               atol=1e-6)
    np.testing.assert_allclose(z[0, 8:], z[1, 8:], atol=1e-6)
    assert np.abs(z[0, :8] - z[1, :8]).max() > 1e-3  # the rest of z still tells the paths apart
    m.train()
    x, lengths = m.featurize(acts)
    m.heading_slot(m(x, lengths).z).pow(2).mul(torch.arange(4.0)).sum().backward()
    trained = {n for n, p in m.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert trained == {"head.fc3.weight", "head.fc3.bias", "head.fc4.weight", "head.fc4.bias"}
    with pytest.raises(InputError, match="pass slot_from"):
        m.head_outputs(torch.zeros(1, 16))


@pytest.mark.parametrize("cfg", [dict(slot_input="heading"), dict(slot_input="heading", heading_dims=4, feature_set="5d"),
                                 dict(slot_input="end")])
def test_a_heading_input_slot_needs_a_slot_and_heading_columns(cfg):
    with pytest.raises(InputError, match="slot_input"):
        EncoderConfig(**cfg)


@pytest.mark.parametrize("field,value", [("heading_dims", -1), ("heading_scale", 0.0), ("heading_scale", 1.0),
                                         ("heading_dims", 2.5)])
def test_bad_heading_slot_options_are_refused_by_name(field, value):
    with pytest.raises(InputError, match=field):
        EncoderConfig(**{field: value})


def test_slot_grad_lets_that_share_of_the_slots_gradient_reach_the_memory():
    """``slot_grad = g``: the same z, and g times the gradient h-bar gets from the slot."""
    torch.manual_seed(0)
    m = TrajectoryEncoder(EncoderConfig(arch="gru", hidden_size=16, head_hidden=16, embed_dim=8, heading_dims=24))
    pooled = torch.randn(3, 16, requires_grad=True)
    with torch.no_grad():
        z0 = m.head_outputs(pooled).z  # slot_grad 0: the stop-gradient
    grads = {}
    for g in (1.0, 0.25):
        m.head.slot_grad = g
        pooled.grad = None
        out = m.head_outputs(pooled)
        m.heading_slot(out.z).pow(2).mul(torch.arange(24.0)).sum().backward()
        grads[g] = pooled.grad.clone()
        torch.testing.assert_close(out.z, z0, rtol=0, atol=1e-6)
    assert grads[1.0].abs().sum() > 0
    torch.testing.assert_close(grads[0.25], 0.25 * grads[1.0])
