"""Prompts for the three setups of Sec. IV-C, and the chat formatting of each backend.

Layout of Eq. (17): the trajectory token first, then (for a vision-language model) the
current view and sparse history frames, then the instruction, then the question.

- ``bite``: ``<traj>`` stands for the whole path (one token, whatever its length);
- ``summary``: the same single token, filled from the fixed summary vector instead of the
  learned memory (the baseline of :mod:`bitnav.features.summary`);
- ``no_history``: the question alone;
- ``text_history``: every past action written out, comma separated, before the question.
"""

from __future__ import annotations

from typing import Sequence

from ..errors import InputError
from ..features.actions import ACTION_NAMES
from .injection import TRAJ_TOKEN

SETUPS = ("bite", "summary", "no_history", "text_history")
TOKEN_SETUPS = ("bite", "summary")  # one <traj> token, filled by a projector
_SPOKEN = {0: "stop", 1: "forward", 2: "turn left", 3: "turn right"}


def action_line(n: int, action: int) -> str:
    """The paper's per-step string, ``[Action N] forward``."""
    return f"[Action {n}] {_SPOKEN[int(action)]}"


def history_text(actions: Sequence[int]) -> str:
    """Every action so far, one ``[Action N]`` line each (the text-history baseline)."""
    return "\n".join(action_line(i, a) for i, a in enumerate(actions, 1))


def user_text(setup: str, question: str, actions: Sequence[int] | None = None,
              instruction: str | None = None) -> str:
    """The user turn of one query (before chat formatting; image placeholders excluded).

    All setups see the current ``[Action N]`` line and the question, as in the paper's
    "[Action N] + [Query]" protocol; ``bite`` puts the trajectory token first and
    ``text_history`` writes out every earlier action as well.
    """
    if setup not in SETUPS:
        raise InputError(f"unknown setup {setup!r} (choose from {', '.join(SETUPS)})")
    parts = [TRAJ_TOKEN] if setup in TOKEN_SETUPS else []
    if instruction:
        parts.append(f"Instruction: {instruction}")
    if actions is not None and len(actions):
        parts.append(history_text(actions) if setup == "text_history" else action_line(len(actions), actions[-1]))
    elif setup == "text_history":
        raise InputError("the text_history setup needs the actions")
    parts.append(question)
    return "\n".join(parts)


def chat(tokenizer, text: str, answer: str | None = None) -> str:
    """Chat-formatted prompt (up to the assistant's turn); plain text when no template."""
    if getattr(tokenizer, "chat_template", None):
        try:
            return tokenizer.apply_chat_template([{"role": "user", "content": text}], tokenize=False,
                                                 add_generation_prompt=True, enable_thinking=False)
        except TypeError:
            return tokenizer.apply_chat_template([{"role": "user", "content": text}], tokenize=False,
                                                 add_generation_prompt=True)
    return f"User: {text}\nAssistant:"


__all__ = ["SETUPS", "TOKEN_SETUPS", "ACTION_NAMES", "chat", "history_text", "user_text"]
