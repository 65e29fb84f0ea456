"""Tokenizer checks: shapes, numerics against hand-written numpy references, gradients, text ids."""
import json
import math

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from mla_jax.tokenizers import (
    CLIP_MEAN,
    CLIP_STD,
    ImageTokenizer,
    PointCloudTokenizer,
    StateTokenizer,
    TactileTokenizer,
    TextTokenizer,
    point_stages,
)


def np_gelu(x):  # flax.linen.gelu default: tanh approximation
    return 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x**3)))


# ---------------------------------------------------------------- image


def test_image_tokenizer_224_gives_256_row_major_tokens():
    tok = ImageTokenizer(d_model=8)
    img = jnp.zeros((1, 224, 224, 3))
    params = jax.eval_shape(tok.init, jax.random.PRNGKey(0), img)
    assert params["params"]["pos_embedding"].shape == (256, 8)
    out = jax.eval_shape(tok.apply, params, img)
    assert out.shape == (1, 256, 8)


def test_image_tokenizer_matches_numpy_patch_embedding():
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 1, (2, 28, 42, 3)).astype(np.float32)  # 2 x 3 patches of 14
    tok = ImageTokenizer(d_model=5)
    params = jax.jit(tok.init)(jax.random.PRNGKey(0), jnp.asarray(img))
    out = np.asarray(jax.jit(tok.apply)(params, jnp.asarray(img)))
    kernel = np.asarray(params["params"]["patch_embedding"]["kernel"])  # [14, 14, 3, d]
    pos = np.asarray(params["params"]["pos_embedding"])
    x = (img - np.array(CLIP_MEAN)) / np.array(CLIP_STD)
    ref = np.zeros((2, 6, 5))
    for r in range(2):
        for c in range(3):
            patch = x[:, r * 14:(r + 1) * 14, c * 14:(c + 1) * 14, :]
            ref[:, r * 3 + c] = np.einsum("bhwc,hwcd->bd", patch, kernel) + pos[r * 3 + c]
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-4)
    # A different image size than at init is refused with a clear message.
    with pytest.raises(ValueError, match="position embedding was initialised for 6"):
        tok.apply(params, jnp.zeros((1, 28, 28, 3)))


def test_image_tokenizer_bad_input():
    tok = ImageTokenizer(d_model=4)
    with pytest.raises(ValueError, match="multiples of patch_size=14.*\\(1, 30, 28, 3\\)"):
        tok.init(jax.random.PRNGKey(0), jnp.zeros((1, 30, 28, 3)))
    with pytest.raises(ValueError, match="image.*rank 4"):
        tok.init(jax.random.PRNGKey(0), jnp.zeros((28, 28, 3)))
    with pytest.raises(ValueError, match="image.*last dimension 3"):
        tok.init(jax.random.PRNGKey(0), jnp.zeros((1, 28, 28, 4)))
    with pytest.raises(ValueError, match="image.*floating-point.*uint8"):
        tok.init(jax.random.PRNGKey(0), jnp.zeros((1, 28, 28, 3), jnp.uint8))


# ---------------------------------------------------------------- point cloud


def numpy_fps(points, s):
    dist = np.full(points.shape[0], np.inf)
    sel = [0]
    for _ in range(1, s):
        dist = np.minimum(dist, ((points - points[sel[-1]]) ** 2).sum(-1))
        sel.append(int(np.argmax(dist)))
    return np.array(sel)


SMALL = dict(d_model=32, num_tokens=16, stages=point_stages(16, (8, 8, 8)), widths=(16, 16, 24), embed_dim=8)


@pytest.fixture(scope="module")
def small_point_tokenizer():
    tok = PointCloudTokenizer(**SMALL)
    rng = np.random.default_rng(0)
    pts = jnp.asarray(rng.uniform(-0.5, 0.5, (2, 128, 3)) + [0.3, 0.0, 0.8], jnp.float32)
    params = jax.jit(tok.init)(jax.random.PRNGKey(0), pts)
    return tok, params, pts, jax.jit(tok.apply)


def test_point_tokenizer_shapes_and_centres(small_point_tokenizer):
    tok, params, pts, apply = small_point_tokenizer
    tokens, centers = apply(params, pts)
    assert tokens.shape == (2, 16, 32) and centers.shape == (2, 16, 3)
    assert np.all(np.isfinite(np.asarray(tokens)))
    # Centres follow the FPS chain 128 -> 32 -> 16 -> 16 (numpy reference), in world coordinates.
    for b in range(2):
        p = np.asarray(pts[b])
        for s in (32, 16, 16):
            p = p[numpy_fps(p, s)]
        np.testing.assert_array_equal(np.asarray(centers[b]), p)


def numpy_point_tokenizer(params, points, stages):
    """Independent forward pass: numpy FPS / kNN, the per-neighbour linear layer on the concat."""
    p = {k: {n: np.asarray(v, np.float64) for n, v in d.items()} for k, d in params["params"].items()}
    xyz = points.astype(np.float64)
    feats = xyz @ p["embed"]["kernel"] + p["embed"]["bias"]
    for i, (s, k) in enumerate(stages):
        cidx = numpy_fps(xyz, s)
        centers = xyz[cidx]
        d = ((centers[:, None] - xyz[None]) ** 2).sum(-1)
        nidx = np.argsort(d, axis=1, kind="stable")[:, :k]
        local = xyz[nidx] - centers[:, None]
        local = local / np.maximum(np.linalg.norm(local, axis=-1).max(1), 1e-6)[:, None, None]
        x = np.concatenate([local, feats[nidx], np.broadcast_to(feats[cidx][:, None], feats[nidx].shape)], -1)
        w = np.concatenate([p[f"stage{i}_local"]["kernel"], p[f"stage{i}_neighbor"]["kernel"], p[f"stage{i}_center"]["kernel"]], 0)
        h = np.maximum(x @ w + p[f"stage{i}_local"]["bias"], 0).max(1)
        mu, var = h.mean(-1, keepdims=True), h.var(-1, keepdims=True)
        feats = (h - mu) / np.sqrt(var + 1e-6) * p[f"stage{i}_norm"]["scale"] + p[f"stage{i}_norm"]["bias"]
        xyz = centers
    return feats @ p["proj"]["kernel"] + p["proj"]["bias"], xyz


def test_point_tokenizer_matches_numpy_reference(small_point_tokenizer):
    tok, params, pts, apply = small_point_tokenizer
    tokens, centers = apply(params, pts)
    for b in range(2):
        ref_tokens, ref_centers = numpy_point_tokenizer(params, np.asarray(pts[b]), SMALL["stages"])
        np.testing.assert_allclose(np.asarray(centers[b]), ref_centers, atol=1e-6)
        np.testing.assert_allclose(np.asarray(tokens[b]), ref_tokens, rtol=2e-3, atol=2e-4)


def test_point_tokenizer_gradients_reach_every_linear(small_point_tokenizer):
    tok, params, pts, _ = small_point_tokenizer

    def loss(p, x):
        tokens, _ = tok.apply(p, x)
        return jnp.sum(jnp.sin(tokens))

    g_params, g_points = jax.jit(jax.grad(loss, argnums=(0, 1)))(params, pts)
    names = ["embed", "proj"] + [f"stage{i}_{part}" for i in range(3) for part in ("local", "neighbor", "center")]
    for name in names:
        kernel_grad = np.asarray(g_params["params"][name]["kernel"])
        assert np.all(np.isfinite(kernel_grad)) and np.abs(kernel_grad).sum() > 0, name
    assert np.all(np.isfinite(np.asarray(g_points))) and np.abs(np.asarray(g_points)).sum() > 0


def test_point_tokenizer_degenerate_cloud_is_finite(small_point_tokenizer):
    tok, params, _, apply = small_point_tokenizer
    tokens, centers = apply(params, jnp.zeros((2, 128, 3)))
    assert np.all(np.isfinite(np.asarray(tokens))) and np.all(np.asarray(centers) == 0)


def test_point_tokenizer_paper_config_shapes():
    tok = PointCloudTokenizer(d_model=64)
    out = jax.eval_shape(lambda x: tok.init_with_output(jax.random.PRNGKey(0), x)[0], jnp.zeros((2, 1024, 3)))
    assert out[0].shape == (2, 256, 64) and out[1].shape == (2, 256, 3)
    assert point_stages(256) == ((512, 32), (256, 32), (256, 16))


def test_point_tokenizer_bad_config_and_input():
    pts = jnp.zeros((1, 128, 3))
    with pytest.raises(ValueError, match="num_tokens=8"):
        PointCloudTokenizer(**{**SMALL, "num_tokens": 8}).init(jax.random.PRNGKey(0), pts)
    with pytest.raises(ValueError, match="stage 0"):
        PointCloudTokenizer(**{**SMALL, "stages": ((256, 8), (16, 8), (16, 8))}).init(jax.random.PRNGKey(0), pts)
    with pytest.raises(ValueError, match="widths"):
        PointCloudTokenizer(**{**SMALL, "widths": (8, 8)}).init(jax.random.PRNGKey(0), pts)
    with pytest.raises(ValueError, match="points.*last dimension 3"):
        PointCloudTokenizer(**SMALL).init(jax.random.PRNGKey(0), jnp.zeros((1, 128, 6)))
    with pytest.raises(ValueError, match="local_norm"):
        PointCloudTokenizer(**{**SMALL, "local_norm": "std"}).init(jax.random.PRNGKey(0), pts)


def test_normalize_local_modes():
    from mla_jax.tokenizers import normalize_local

    local = jnp.array([[[[0.0, 0, 0], [3, 0, 4], [0, -2, 1]]]])  # norms 0, 5, sqrt(5)
    np.testing.assert_allclose(np.asarray(normalize_local(local, "radius"))[0, 0], np.asarray(local)[0, 0] / 5)
    np.testing.assert_allclose(np.asarray(normalize_local(local, "axis_max"))[0, 0], [[0, 0, 0], [1, 0, 1], [0, -1, 0.25]])
    np.testing.assert_array_equal(np.asarray(normalize_local(jnp.zeros((1, 1, 2, 3)), "radius")), 0)


# ---------------------------------------------------------------- tactile and state


def _np_mlp(params, x):
    p = params["params"]["mlp"]
    h = np_gelu(x @ np.asarray(p["fc1"]["kernel"]) + np.asarray(p["fc1"]["bias"]))
    return h @ np.asarray(p["fc2"]["kernel"]) + np.asarray(p["fc2"]["bias"])


def test_tactile_tokenizer_one_token_per_arm():
    rng = np.random.default_rng(1)
    tac = rng.normal(size=(3, 2, 12)).astype(np.float32)
    tok = TactileTokenizer(d_model=16)
    params = jax.jit(tok.init)(jax.random.PRNGKey(0), jnp.asarray(tac))
    out = np.asarray(jax.jit(tok.apply)(params, jnp.asarray(tac)))
    assert out.shape == (3, 2, 16)
    np.testing.assert_allclose(out, _np_mlp(params, tac), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="tactile.*last dimension 12"):
        tok.apply(params, jnp.zeros((3, 2, 6)))


def test_state_tokenizer_single_token():
    rng = np.random.default_rng(2)
    state = rng.normal(size=(4, 14)).astype(np.float32)
    tok = StateTokenizer(d_model=8)
    params = jax.jit(tok.init)(jax.random.PRNGKey(0), jnp.asarray(state))
    out = np.asarray(jax.jit(tok.apply)(params, jnp.asarray(state)))
    assert out.shape == (4, 1, 8)
    np.testing.assert_allclose(out[:, 0], _np_mlp(params, state), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="state.*rank 2"):
        tok.apply(params, jnp.zeros((4, 1, 14)))


# ---------------------------------------------------------------- text


def test_prompt_exact():
    assert TextTokenizer.byte_level().prompt("Pick up the Red block.") == (
        "In: What action should the robot take to pick up the Red block?\nOut:"
    )
    assert TextTokenizer.byte_level().prompt("  open the drawer!? ") == "In: What action should the robot take to open the drawer?\nOut:"


def test_byte_level_round_trip_and_batch():
    tok = TextTokenizer.byte_level()
    assert (tok.vocab_size, tok.pad_id, tok.bos_id, tok.eos_id) == (259, 0, 1, 2)
    ids = tok.encode("Hé!")
    assert ids == [ord("H") + 3, 0xC3 + 3, 0xA9 + 3, ord("!") + 3]
    assert tok.decode(ids) == "Hé!"
    tokens, mask = tok.batch_encode(["insert the peg", "Wipe."], max_len=80)
    assert tokens.dtype == np.int32 and mask.dtype == bool and tokens.shape == (2, 80)
    p0 = "In: What action should the robot take to insert the peg?\nOut:"
    assert mask[0].sum() == len(p0.encode()) and mask[1].sum() == len(TextTokenizer.byte_level().prompt("Wipe.").encode())
    assert tok.decode(tokens[0]) == p0
    assert np.all(tokens[~mask] == tok.pad_id) and np.all(mask[:, :1])
    assert not np.any(np.diff(mask.astype(int), axis=1) > 0)  # right-padded: no False -> True
    assert len(p0.encode()) == 61
    with pytest.raises(ValueError, match="prompt 0 has 61 tokens > max_len=10"):
        tok.batch_encode(["insert the peg"], max_len=10)
    cut, cut_mask = tok.batch_encode(["insert the peg"], max_len=10, truncate=True)
    np.testing.assert_array_equal(cut[0], tok.encode(p0)[:10])
    assert cut_mask.all()


def test_byte_level_serialisation(tmp_path):
    tok = TextTokenizer.byte_level()
    again = TextTokenizer.from_json(tok.to_json())
    assert again.encode("abc") == tok.encode("abc") and again.vocab_size == 259
    loaded = TextTokenizer.load(tok.save(tmp_path / "tok"))
    assert loaded.kind == "byte_level"
    with pytest.raises(ValueError, match="not an mla_jax.TextTokenizer"):
        TextTokenizer.from_json(json.dumps({"kind": "byte_level"}))


@pytest.fixture(scope="module")
def tiny_sp_model(tmp_path_factory):
    import sentencepiece as spm

    d = tmp_path_factory.mktemp("spm")
    corpus = d / "corpus.txt"
    sentences = [
        "pick up the red block", "insert the peg into the hole", "open the top drawer",
        "wipe the table with the sponge", "stack the blue cube on the red cube",
        "In: What action should the robot take to close the lid?", "Out:",
    ]
    corpus.write_text("\n".join(sentences * 20))
    spm.SentencePieceTrainer.train(
        input=str(corpus), model_prefix=str(d / "tiny"), vocab_size=60, model_type="bpe",
        unk_id=0, bos_id=1, eos_id=2, pad_id=-1, hard_vocab_limit=False, minloglevel=2,
    )
    return d / "tiny.model"


def test_sentencepiece_path(tiny_sp_model, tmp_path):
    import sentencepiece as spm

    ref = spm.SentencePieceProcessor(model_file=str(tiny_sp_model))
    tok = TextTokenizer.from_sentencepiece(tiny_sp_model)
    pieces = ref.get_piece_size()
    # No pad piece in the model: pad is appended after the pieces, as LLaMA's <PAD> = 32000.
    assert (tok.bos_id, tok.eos_id, tok.pad_id, tok.vocab_size) == (1, 2, pieces, pieces + 1)
    text = "pick up the red block"
    assert tok.encode(text) == ref.encode(text) and tok.decode(tok.encode(text)) == text
    tokens, mask = tok.batch_encode(["Pick up the red block.", "open the top drawer"], max_len=64)
    p = TextTokenizer.byte_level().prompt("Pick up the red block.")
    n = len(ref.encode(p))
    np.testing.assert_array_equal(tokens[0, :n], ref.encode(p))
    assert mask[0].sum() == n and np.all(tokens[0, n:] == pieces)
    # Both serialisations carry the model: same ids after a round trip.
    for again in (TextTokenizer.from_json(tok.to_json()), TextTokenizer.load(tok.save(tmp_path / "ckpt_tok"))):
        assert again.kind == "sentencepiece" and again.encode(p) == tok.encode(p) and again.pad_id == tok.pad_id
    assert (tmp_path / "ckpt_tok" / "tokenizer.model").read_bytes() == tiny_sp_model.read_bytes()


def test_sentencepiece_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.model"):
        TextTokenizer.from_sentencepiece(tmp_path / "nope.model")
    junk = tmp_path / "junk.model"
    junk.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="junk.model"):
        TextTokenizer.from_sentencepiece(junk)


def test_bare_prompt_is_the_instruction_and_survives_serialisation(tmp_path):
    from mla_jax.tokenizers.text import BARE_PROMPT

    tok = TextTokenizer.byte_level(prompt_template=BARE_PROMPT)
    assert tok.prompt("Press the stamp onto the paper.") == "press the stamp onto the paper"
    tokens, mask = tok.batch_encode(["press the stamp onto the paper"], 40)
    assert mask.sum() == 30 and tok.decode(tokens[0]) == "press the stamp onto the paper"
    for restored in (TextTokenizer.from_json(tok.to_json()), TextTokenizer.load(tok.save(tmp_path))):
        assert restored.prompt_template == BARE_PROMPT
        np.testing.assert_array_equal(restored.batch_encode(["wipe"], 8)[0], tok.batch_encode(["wipe"], 8)[0])
    # the default prompt is not written, so older readers still load the JSON
    assert "prompt_template" not in TextTokenizer.byte_level().to_json()
    with pytest.raises(ValueError, match="prompt_template must contain"):
        TextTokenizer.byte_level(prompt_template="no slot")


RIG_LIKE = ["lift the long box with both hands and keep it level", "gently lift the fragile box",
            "press the stamp onto the paper"]


def test_word_level_one_id_per_word_and_bytes_for_the_rest(tmp_path):
    tok = TextTokenizer.word_level(RIG_LIKE)
    assert tok.kind == "sentencepiece" and (tok.pad_id, tok.bos_id, tok.eos_id) == (0, 1, 2)
    words = {w for s in RIG_LIKE for w in s.split()}  # 17 distinct words
    assert tok.vocab_size == 4 + 256 + len(words)
    ids, mask = tok.batch_encode(["Press the stamp onto the paper.", "lift the long box with both hands and keep it level"], 12)
    assert mask.sum(1).tolist() == [6, 11]  # one token per word
    assert ids[0, 1] == ids[0, 4]  # both "the"
    assert all(i >= 4 + 256 for i in ids[mask])  # every word has its own piece, no bytes
    # an unseen word falls back to its UTF-8 bytes and decodes back, nothing is unknown
    (unseen,), (m,) = tok.batch_encode(["press the red cube"], 32)
    assert tok.decode(unseen[m]) == "press the red cube"
    assert 3 not in unseen[m].tolist()
    # the same set of sentences in any order gives the same model; it survives serialisation
    assert TextTokenizer.word_level(reversed(RIG_LIKE + RIG_LIKE[:1])).to_json() == tok.to_json()
    tok.save(tmp_path)
    assert TextTokenizer.load(tmp_path).encode("gently lift the fragile box") == tok.encode("gently lift the fragile box")
    with pytest.raises(ValueError, match="at least one sentence"):
        TextTokenizer.word_level([])
