"""The aligned model: frozen encoder -> trained projector -> one soft token in a frozen LM.

:class:`TrajectoryLM` holds the three parts and offers what training and evaluation need:
the projected trajectory vectors, the answer-only language-model loss, greedy answers, and
one optimiser step over the projector alone.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ..errors import InputError
from ..models.encoder import TrajectoryEncoder
from .backends import LanguageModel
from .injection import TRAJ_TOKEN, TrajectoryTokenInjector
from .projector import TrajectoryProjector, check_compatible
from .prompts import chat

IMAGE_SEGMENT = "<|vision_start|><|image_pad|><|vision_end|>"


class TrajectoryLM:
    def __init__(self, encoder: TrajectoryEncoder, projector: TrajectoryProjector, lm: LanguageModel):
        check_compatible(projector, encoder.config, lm.hidden_size, lm.name)
        self.encoder = encoder.eval().requires_grad_(False)
        self.projector = projector
        self.lm = lm.freeze()
        self.injector = TrajectoryTokenInjector(lm)
        tok = lm.tokenizer
        self.pad_id = tok.pad_token_id if tok.pad_token_id is not None else tok.eos_token_id
        self.eos_id = tok.eos_token_id

    # ---------------------------------------------------------------- vectors
    @torch.no_grad()
    def encoder_inputs(self, actions_list: Sequence[Sequence[int]]) -> torch.Tensor:
        """The frozen encoder's output selected by the projector's ``input`` (B, in_dim)."""
        x, lengths = self.encoder.featurize(actions_list)
        return getattr(self.encoder(x, lengths), self.projector.config.input)

    def trajectory_vectors(self, actions_list=None, encoder_inputs: torch.Tensor | None = None) -> torch.Tensor:
        """e_traj (B, H) of Eq. (16); gradients reach the projector only."""
        if encoder_inputs is None:
            encoder_inputs = self.encoder_inputs(actions_list)
        return self.projector(encoder_inputs)

    # ---------------------------------------------------------------- text
    def format_prompt(self, text: str, n_images: int = 0) -> str:
        """Chat-format a user turn; for Qwen3-VL the image segments follow the trajectory token."""
        if n_images:
            if self.lm.kind != "qwen3vl":
                raise InputError(f"{self.lm.name} takes no images")
            segs = IMAGE_SEGMENT * n_images
            text = text.replace(TRAJ_TOKEN, TRAJ_TOKEN + segs, 1) if TRAJ_TOKEN in text else segs + text
        return chat(self.lm.tokenizer, text)

    def _encode(self, prompts: Sequence[str], images=None) -> tuple[list[list[int]], dict]:
        tok = self.lm.tokenizer
        extra = {}
        if images:
            proc = self.lm.image_processor
            flat = [im for ims in images for im in ims]
            pix = proc(images=flat, return_tensors="pt")
            merge = getattr(proc, "merge_size", 2) ** 2
            counts = iter((pix["image_grid_thw"].prod(-1) // merge).tolist())
            expanded = []
            for p in prompts:
                while "<|image_pad|>" in p:
                    p = p.replace("<|image_pad|>", "<|placeholder|>" * next(counts), 1)
                expanded.append(p.replace("<|placeholder|>", "<|image_pad|>"))
            prompts = expanded
            extra = {"pixel_values": pix["pixel_values"], "image_grid_thw": pix["image_grid_thw"]}
        return [tok(p, add_special_tokens=False)["input_ids"] for p in prompts], extra

    def _mm_types(self, ids: torch.Tensor) -> dict:
        if self.lm.kind != "qwen3vl":
            return {}
        cfg = self.lm.model.config
        return {"mm_token_type_ids": (ids == cfg.image_token_id).long() + 2 * (ids == cfg.video_token_id).long()}

    # ---------------------------------------------------------------- training
    def loss(self, prompts: Sequence[str], answers: Sequence[str], e_traj: torch.Tensor | None,
             images=None, autocast_bf16: bool = False) -> dict:
        """Cross-entropy on the answer tokens only (prompt and padding masked with -100).

        Args:
            prompts: chat-formatted prompts (see :meth:`format_prompt`).
            answers: the target answer text of each prompt.
            e_traj: (N, H) vectors for the prompts' placeholders, or None (no memory).
        """
        prompt_ids, extra = self._encode(prompts, images)
        tok = self.lm.tokenizer
        rows, labels = [], []
        for p, a in zip(prompt_ids, answers):
            ans = tok(a, add_special_tokens=False)["input_ids"] + [self.eos_id]
            rows.append(p + ans)
            labels.append([-100] * len(p) + ans)
        T = max(len(r) for r in rows)
        ids = torch.full((len(rows), T), self.pad_id, dtype=torch.long)
        lab = torch.full((len(rows), T), -100, dtype=torch.long)
        att = torch.zeros((len(rows), T), dtype=torch.long)
        for i, (r, l) in enumerate(zip(rows, labels)):  # right padding for teacher forcing
            ids[i, :len(r)], lab[i, :len(l)], att[i, :len(r)] = torch.tensor(r), torch.tensor(l), 1
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast_bf16):
            if e_traj is not None:
                with self.injector.inject(e_traj):
                    out = self.lm.model(input_ids=ids, attention_mask=att, labels=lab, **extra, **self._mm_types(ids))
            else:
                out = self.lm.model(input_ids=ids, attention_mask=att, labels=lab, **extra, **self._mm_types(ids))
        return {"loss": out.loss.float(), "answer_tokens": int((lab != -100).sum())}

    def train_step(self, optimizer: torch.optim.Optimizer, prompts, answers, actions_list=None,
                   encoder_inputs=None, images=None, autocast_bf16: bool = False, grad_clip: float = 1.0) -> float:
        """One optimiser step. The optimiser must hold projector parameters only."""
        own = {id(p) for p in self.projector.parameters()}
        if any(id(p) not in own for g in optimizer.param_groups for p in g["params"]):
            raise ValueError("the optimiser holds parameters outside the projector; only the projector trains")
        self.projector.train()
        optimizer.zero_grad(set_to_none=True)
        e = self.trajectory_vectors(actions_list, encoder_inputs)
        loss = self.loss(prompts, answers, e, images, autocast_bf16)["loss"]
        loss.backward()
        if grad_clip:
            torch.nn.utils.clip_grad_norm_(self.projector.parameters(), grad_clip)
        optimizer.step()
        return float(loss.detach())

    # ---------------------------------------------------------------- inference
    @torch.no_grad()
    def generate(self, prompts: Sequence[str], e_traj: torch.Tensor | None = None, images=None,
                 max_new_tokens: int = 8) -> list[str]:
        """Greedy answers, batched with left padding; ``e_traj`` fills the placeholders."""
        self.projector.eval()
        prompt_ids, extra = self._encode(prompts, images)
        T = max(len(p) for p in prompt_ids)
        ids = torch.full((len(prompt_ids), T), self.pad_id, dtype=torch.long)
        att = torch.zeros_like(ids)
        for i, p in enumerate(prompt_ids):
            ids[i, T - len(p):], att[i, T - len(p):] = torch.tensor(p), 1
        kwargs = dict(input_ids=ids, attention_mask=att, max_new_tokens=max_new_tokens, do_sample=False,
                      pad_token_id=self.pad_id, **extra, **self._mm_types(ids))
        if e_traj is not None:
            with self.injector.inject(e_traj):
                out = self.lm.model.generate(**kwargs)
        else:
            out = self.lm.model.generate(**kwargs)
        return [self.lm.tokenizer.decode(o[T:], skip_special_tokens=True).strip() for o in out]

    @torch.no_grad()
    def choice_logprobs(self, prompts: Sequence[str], choices: Sequence[str], e_traj: torch.Tensor | None = None,
                        autocast_bf16: bool = False) -> np.ndarray:
        """Log-likelihood of every choice after every prompt: (len(prompts), len(choices))."""
        out = np.zeros((len(prompts), len(choices)))
        for j, c in enumerate(choices):
            rep = None if e_traj is None else e_traj
            res = self._sequence_logprob(prompts, [c] * len(prompts), rep, autocast_bf16)
            out[:, j] = res
        return out

    def _sequence_logprob(self, prompts, answers, e_traj, autocast_bf16) -> np.ndarray:
        prompt_ids, _ = self._encode(prompts)
        tok = self.lm.tokenizer
        rows, starts = [], []
        for p, a in zip(prompt_ids, answers):
            rows.append(p + tok(a, add_special_tokens=False)["input_ids"])
            starts.append(len(p))
        T = max(len(r) for r in rows)
        ids = torch.full((len(rows), T), self.pad_id, dtype=torch.long)
        att = torch.zeros_like(ids)
        for i, r in enumerate(rows):
            ids[i, :len(r)], att[i, :len(r)] = torch.tensor(r), 1
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast_bf16):
            if e_traj is not None:
                with self.injector.inject(e_traj):
                    logits = self.lm.model(input_ids=ids, attention_mask=att).logits.float()
            else:
                logits = self.lm.model(input_ids=ids, attention_mask=att).logits.float()
        logp = torch.log_softmax(logits[:, :-1], dim=-1).gather(-1, ids[:, 1:, None])[..., 0]  # (B, T-1)
        out = np.zeros(len(rows))
        for i, (r, s) in enumerate(zip(rows, starts)):
            out[i] = float(logp[i, s - 1:len(r) - 1].sum())
        return out
