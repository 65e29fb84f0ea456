"""Instruction tokenizer (plain Python / numpy): SentencePiece models or a file-free byte level.

The prompt is OpenVLA's by default: ``In: What action should the robot take to {instruction}?\\nOut:``;
``prompt_template`` replaces it (``BARE_PROMPT`` = the instruction alone, which a byte-level
tokenizer fits in far fewer slots: 30-51 bytes for the rig's instructions instead of 79-100).
Token ids follow ``mla_jax.types``: ``batch_encode`` returns right-padded ids without BOS (the
policy prepends it) and a mask that is True on real tokens.
"""
from __future__ import annotations

import base64
import json
import os
import pathlib
from typing import Iterable, Sequence

import numpy as np

PROMPT_TEMPLATE = "In: What action should the robot take to {instruction}?\nOut:"
BARE_PROMPT = "{instruction}"
PROMPTS = {"openvla": PROMPT_TEMPLATE, "bare": BARE_PROMPT}
# Stripped from the end of an instruction so the template's "?" is the only final mark.
_TRAILING = " \t\r\n.!?,;:"
_FORMAT = "mla_jax.TextTokenizer"
_JSON_NAME = "tokenizer.json"
_MODEL_NAME = "tokenizer.model"

# Byte-level layout: LLaMA's special ids first, then the 256 byte values.
_BYTE_PAD, _BYTE_BOS, _BYTE_EOS = 0, 1, 2
_BYTE_OFFSET = 3


def normalize_instruction(instruction: str) -> str:
    """Strips whitespace and trailing punctuation, lower-cases the first letter.

    ``"Pick up the Red block."`` -> ``"pick up the Red block"`` (OpenVLA lower-cases the task so
    it reads on after "take to"; only the first letter is changed here so names keep their case).
    """
    if not isinstance(instruction, str):
        raise ValueError(f"instruction must be a str, got {type(instruction).__name__}: {instruction!r}")
    text = instruction.strip().rstrip(_TRAILING)
    return text[:1].lower() + text[1:]


class TextTokenizer:
    """Encodes instructions for the backbone. Build with ``from_sentencepiece`` or ``byte_level``.

    Properties ``vocab_size``, ``bos_id``, ``eos_id``, ``pad_id``. For a SentencePiece model
    without a pad piece (LLaMA's ``tokenizer.model``), ``pad_id`` is a new id right after the
    model's pieces (32000 for LLaMA, as Prismatic adds ``<PAD>``) and ``vocab_size`` counts it;
    missing BOS / EOS pieces are appended the same way.
    """

    def __init__(self, *, model_proto: bytes | None = None, prompt_template: str = PROMPT_TEMPLATE):
        if not isinstance(prompt_template, str) or prompt_template.count("{instruction}") != 1:
            raise ValueError(f"prompt_template must contain '{{instruction}}' once, got {prompt_template!r}")
        self.prompt_template = prompt_template
        self._proto = model_proto
        if model_proto is None:
            self._sp = None
            self._pieces = 256 + _BYTE_OFFSET
            self._pad, self._bos, self._eos = _BYTE_PAD, _BYTE_BOS, _BYTE_EOS
            self._vocab = self._pieces
            return
        import sentencepiece as spm

        sp = spm.SentencePieceProcessor()
        try:
            sp.LoadFromSerializedProto(model_proto)
        except Exception as err:  # sentencepiece raises RuntimeError / OSError variants
            raise ValueError(f"not a valid SentencePiece model ({len(model_proto)} bytes): {err}") from err
        self._sp = sp
        self._pieces = sp.get_piece_size()
        next_id = self._pieces
        ids = []
        for existing in (sp.pad_id(), sp.bos_id(), sp.eos_id()):
            if existing >= 0:
                ids.append(existing)
            else:
                ids.append(next_id)
                next_id += 1
        self._pad, self._bos, self._eos = ids
        self._vocab = next_id

    # ------------------------------------------------------------------ constructors

    @classmethod
    def from_sentencepiece(cls, path: str | os.PathLike, *, prompt_template: str = PROMPT_TEMPLATE) -> "TextTokenizer":
        """Loads a SentencePiece ``.model`` file (e.g. LLaMA-2's ``tokenizer.model``)."""
        path = pathlib.Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"SentencePiece model file not found: {path}")
        try:
            return cls(model_proto=path.read_bytes(), prompt_template=prompt_template)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from err

    @classmethod
    def word_level(cls, sentences: Iterable[str], *, prompt_template: str = BARE_PROMPT) -> "TextTokenizer":
        """A SentencePiece word model trained on ``sentences`` (e.g. a rig's instructions).

        Every word of the prompted, normalized sentences gets one id; any other text falls back
        to UTF-8 byte pieces, so nothing is unknown. Ids: pad 0, bos 1, eos 2, unk 3, the 256
        bytes, then the words. The model depends only on the set of sentences (same set, same
        bytes), and is stored in checkpoints like any SentencePiece model.
        """
        import io

        import sentencepiece as spm

        prompts = sorted({prompt_template.replace("{instruction}", normalize_instruction(s)) for s in sentences})
        if not prompts:
            raise ValueError("word_level needs at least one sentence")
        words = {w for p in prompts for w in p.split()}
        proto = io.BytesIO()
        spm.SentencePieceTrainer.train(
            sentence_iterator=iter(prompts), model_writer=proto, model_type="word",
            vocab_size=4 + 256 + len(words), hard_vocab_limit=False, byte_fallback=True,
            pad_id=0, bos_id=1, eos_id=2, unk_id=3, character_coverage=1.0,
            normalization_rule_name="identity", num_threads=1, minloglevel=2)
        return cls(model_proto=proto.getvalue(), prompt_template=prompt_template)

    @classmethod
    def byte_level(cls, *, prompt_template: str = PROMPT_TEMPLATE) -> "TextTokenizer":
        """UTF-8 bytes as ids 3..258 after pad = 0, bos = 1, eos = 2 (vocab 259); needs no file."""
        return cls(model_proto=None, prompt_template=prompt_template)

    # ------------------------------------------------------------------ properties

    @property
    def kind(self) -> str:
        return "byte_level" if self._sp is None else "sentencepiece"

    @property
    def vocab_size(self) -> int:
        return self._vocab

    @property
    def bos_id(self) -> int:
        return self._bos

    @property
    def eos_id(self) -> int:
        return self._eos

    @property
    def pad_id(self) -> int:
        return self._pad

    # ------------------------------------------------------------------ encoding

    def prompt(self, instruction: str) -> str:
        """The tokenizer's ``prompt_template`` (default ``In: What action should the robot take to
        {instruction}?\\nOut:``) with the instruction normalised by ``normalize_instruction``."""
        return self.prompt_template.replace("{instruction}", normalize_instruction(instruction))

    def encode(self, text: str) -> list[int]:
        """Token ids of ``text`` (no BOS / EOS added)."""
        if not isinstance(text, str):
            raise ValueError(f"text must be a str, got {type(text).__name__}: {text!r}")
        if self._sp is None:
            return [b + _BYTE_OFFSET for b in text.encode("utf-8")]
        return list(self._sp.encode(text, out_type=int))

    def decode(self, ids: Iterable[int]) -> str:
        """Text of ``ids``, skipping pad / bos / eos and ids outside the vocabulary."""
        specials = {self._pad, self._bos, self._eos}
        kept = [int(i) for i in ids if int(i) not in specials and 0 <= int(i) < self._pieces]
        if self._sp is None:
            return bytes(i - _BYTE_OFFSET for i in kept if i >= _BYTE_OFFSET).decode("utf-8", errors="replace")
        # byte-fallback pieces spell SentencePiece's word-boundary mark out as bytes
        return self._sp.decode(kept).replace("\u2581", " ").strip()

    def batch_encode(
        self, instructions: Sequence[str], max_len: int, *, truncate: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Prompts for ``instructions``, encoded and right-padded.

        Returns:
          tokens: int32[B, max_len], ``pad_id`` after each prompt; mask: bool[B, max_len], True
          on real tokens. A prompt longer than ``max_len`` raises ``ValueError`` unless
          ``truncate`` (then it is cut to its first ``max_len`` tokens).
        """
        if isinstance(instructions, str):
            raise ValueError("instructions must be a sequence of str, got a single str; wrap it in a list")
        if int(max_len) <= 0:
            raise ValueError(f"max_len must be positive, got {max_len}")
        max_len = int(max_len)
        tokens = np.full((len(instructions), max_len), self._pad, np.int32)
        mask = np.zeros((len(instructions), max_len), bool)
        for row, instruction in enumerate(instructions):
            ids = self.encode(self.prompt(instruction))
            if len(ids) > max_len:
                if not truncate:
                    raise ValueError(
                        f"prompt {row} has {len(ids)} tokens > max_len={max_len} "
                        f"(instruction {instruction!r}); raise max_len or pass truncate=True"
                    )
                ids = ids[:max_len]
            tokens[row, : len(ids)] = ids
            mask[row, : len(ids)] = True
        return tokens, mask

    # ------------------------------------------------------------------ serialisation

    def _header(self) -> dict:
        """What ``to_json`` and ``save`` both record: format, kind and a non-default prompt."""
        data = {"format": _FORMAT, "version": 1, "kind": self.kind}
        if self.prompt_template != PROMPT_TEMPLATE:
            data["prompt_template"] = self.prompt_template
        return data

    def to_json(self) -> str:
        """Self-contained JSON (a SentencePiece model is embedded as base64)."""
        data = self._header()
        if self._proto is not None:
            data["model_proto_base64"] = base64.b64encode(self._proto).decode("ascii")
        return json.dumps(data)

    @classmethod
    def from_json(cls, text: str) -> "TextTokenizer":
        data = _parse(text, "JSON text")
        template = data.get("prompt_template", PROMPT_TEMPLATE)
        if data["kind"] == "byte_level":
            return cls.byte_level(prompt_template=template)
        if "model_proto_base64" not in data:
            raise ValueError("sentencepiece tokenizer JSON lacks 'model_proto_base64'")
        return cls(model_proto=base64.b64decode(data["model_proto_base64"]), prompt_template=template)

    def save(self, directory: str | os.PathLike) -> pathlib.Path:
        """Writes ``tokenizer.json`` (and ``tokenizer.model`` for SentencePiece) into ``directory``."""
        directory = pathlib.Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        data = self._header()
        if self._proto is not None:
            (directory / _MODEL_NAME).write_bytes(self._proto)
            data["model_file"] = _MODEL_NAME
        (directory / _JSON_NAME).write_text(json.dumps(data, indent=2))
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike) -> "TextTokenizer":
        """Reads a directory written by ``save``."""
        directory = pathlib.Path(directory)
        meta = directory / _JSON_NAME
        if not meta.is_file():
            raise FileNotFoundError(f"tokenizer metadata not found: {meta}")
        data = _parse(meta.read_text(), str(meta))
        template = data.get("prompt_template", PROMPT_TEMPLATE)
        if data["kind"] == "byte_level":
            return cls.byte_level(prompt_template=template)
        return cls.from_sentencepiece(directory / data.get("model_file", _MODEL_NAME), prompt_template=template)

    def __repr__(self) -> str:
        return (f"TextTokenizer(kind={self.kind!r}, vocab_size={self.vocab_size}, bos_id={self.bos_id}, "
                f"eos_id={self.eos_id}, pad_id={self.pad_id}, prompt_template={self.prompt_template!r})")


def _parse(text: str, source: str) -> dict:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{source}: not valid JSON: {err}") from err
    if not isinstance(data, dict) or data.get("format") != _FORMAT:
        raise ValueError(f"{source}: not an {_FORMAT} description (format={data.get('format') if isinstance(data, dict) else None!r})")
    if data.get("kind") not in ("byte_level", "sentencepiece"):
        raise ValueError(f"{source}: unknown tokenizer kind {data.get('kind')!r}")
    return data
