"""Token injection: the trajectory token's input embedding is replaced by e_traj.

A placeholder token ``<traj>`` is added to the tokenizer. Its id may lie beyond the
model's embedding table: the table is never resized, so every language-model weight
stays bit-identical. Two hooks on the input-embedding module do the work; they exist
only inside an ``inject()`` block and are removed on leaving it:

- before the lookup, placeholder ids are swapped for id 0 (any valid row) and their
  positions remembered;
- after it, ``masked_scatter`` writes the projected vectors into those positions, in
  reading order, after checking that their count equals the number of placeholders.

Because the substitution happens inside the model's own embedding call, everything the
model does with ``input_ids`` keeps working unchanged: ``generate()`` and its KV cache,
attention masks and left padding, and Qwen3-VL's image tokens and multimodal rotary
positions. Decoding steps after the prompt hold no placeholder and pass through.
"""

from __future__ import annotations

import contextlib

import torch

from ..errors import InputError

TRAJ_TOKEN = "<traj>"


class TrajectoryTokenInjector:
    def __init__(self, lm, token: str = TRAJ_TOKEN):
        self.lm = lm
        self.token = token
        tok = lm.tokenizer
        if token not in tok.get_vocab():
            tok.add_special_tokens({"additional_special_tokens": [token]}, replace_extra_special_tokens=False) \
                if _accepts_replace(tok) else tok.add_special_tokens({"additional_special_tokens": [token]})
        self.token_id = int(tok.convert_tokens_to_ids(token))
        self._vectors: torch.Tensor | None = None
        self._mask: torch.Tensor | None = None
        self._consumed = False

    # ---------------------------------------------------------------- hooks
    def _pre_hook(self, module, args):
        ids = args[0]
        self._mask = None
        if self._vectors is None or ids.dtype not in (torch.int64, torch.int32):
            return None
        mask = ids == self.token_id
        if not mask.any():
            if not self._consumed:
                raise InputError(f"the prompt holds no {self.token} placeholder for the trajectory vector(s)")
            return None
        n = int(mask.sum())
        if n != self._vectors.shape[0]:
            raise InputError(f"{n} {self.token} placeholder(s) in the prompt but {self._vectors.shape[0]} "
                             "trajectory vector(s)")
        self._mask = mask
        return (ids.masked_fill(mask, 0),) + tuple(args[1:])

    def _post_hook(self, module, args, output):
        if self._mask is None:
            return None
        mask, self._mask, self._consumed = self._mask, None, True
        vecs = self._vectors.to(device=output.device, dtype=output.dtype)
        return output.masked_scatter(mask[..., None].expand_as(output), vecs)

    # ---------------------------------------------------------------- use
    @contextlib.contextmanager
    def inject(self, e_traj: torch.Tensor):
        """Within the block, the placeholders of the next forward pass (the prompt) get
        the rows of ``e_traj`` (N, H) in reading order (row-major over the batch)."""
        if e_traj.ndim != 2 or e_traj.shape[1] != self.lm.hidden_size:
            raise InputError(f"trajectory vectors must be (N, {self.lm.hidden_size}), got {tuple(e_traj.shape)}")
        if self._vectors is not None:
            raise RuntimeError("inject() blocks do not nest")
        emb = self.lm.embedding
        handles = [emb.register_forward_pre_hook(self._pre_hook), emb.register_forward_hook(self._post_hook)]
        self._vectors, self._consumed = e_traj, False
        try:
            yield self
        finally:
            for h in handles:  # outside the block the model is the unchanged language model
                h.remove()
            self._vectors, self._mask, self._consumed = None, None, False


def _accepts_replace(tok) -> bool:
    import inspect

    try:
        return "replace_extra_special_tokens" in inspect.signature(tok.add_special_tokens).parameters
    except (TypeError, ValueError):
        return False
