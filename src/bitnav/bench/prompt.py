"""Language-model prompt cost at step t: one trajectory token against the text history."""

from __future__ import annotations

import torch

from ..bridge.alignment import TrajectoryLM
from ..bridge.backends import LanguageModel, qwen3_tokenizer
from ..bridge.projector import projector_for
from ..bridge.prompts import chat
from ..data.procedural import random_trajectories
from ..evaluation.qa import prefill_latency, token_counts
from ..models import EncoderConfig, TrajectoryEncoder


def bench_prompt(lm: LanguageModel, step: int = 124, repeats: int = 3, encoder: TrajectoryEncoder | None = None) -> dict:
    """Prompt tokens (Qwen3 tokenizer and the backend's) and prefill seconds at ``step``."""
    encoder = encoder or TrajectoryEncoder(EncoderConfig())
    torch.manual_seed(0)
    tlm = TrajectoryLM(encoder, projector_for(encoder.config, "pooled", lm.hidden_size, lm.name), lm)
    actions = random_trajectories(1, 0, step, step)[0]
    lat = prefill_latency(tlm, actions, "q1", repeats)
    qwen = qwen3_tokenizer()
    qwen.add_special_tokens({"additional_special_tokens": ["<traj>"]})
    q3 = {s: v[0] for s, v in token_counts(qwen, lambda t: chat(qwen, t), "q1", [step]).items()}
    return {
        "lm": lm.name, "step": step,
        "tokens_qwen3": q3,
        "tokens_backend": {s: v["tokens"] for s, v in lat.items()},
        "prefill_ms": {s: round(1000 * v["seconds"], 1) for s, v in lat.items()},
        "token_ratio_text_vs_bite_qwen3": round(q3["text_history"] / q3["bite"], 1),
        "prefill_ratio_text_vs_bite": round(lat["text_history"]["seconds"] / lat["bite"]["seconds"], 1),
    }
