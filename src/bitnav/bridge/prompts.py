"""Prompts for the three setups of Sec. IV-C, and the chat formatting of each backend.

Layout of Eq. (17): the trajectory token first, then (for a vision-language model) the
current view and sparse history frames, then the instruction, then the question.

- ``bite``: ``<traj>`` stands for the whole path (one token, whatever its length);
- ``no_history``: the question alone;
- ``text_history``: every past action written out, comma separated, before the question.
"""

from __future__ import annotations

from typing import Sequence

from ..errors import InputError
from ..features.actions import ACTION_NAMES
from .injection import TRAJ_TOKEN

SETUPS = ("bite", "no_history", "text_history")
_SPOKEN = {0: "stop", 1: "forward", 2: "turn left", 3: "turn right"}


def history_text(actions: Sequence[int]) -> str:
    return "Actions so far: " + ", ".join(_SPOKEN[int(a)] for a in actions) + "."


def user_text(setup: str, question: str, actions: Sequence[int] | None = None,
              instruction: str | None = None, last_action: int | None = None) -> str:
    """The user turn of one query (before chat formatting; image placeholders excluded)."""
    if setup not in SETUPS:
        raise InputError(f"unknown setup {setup!r} (choose from {', '.join(SETUPS)})")
    parts = []
    if setup == "bite":
        parts.append(f"Trajectory memory: {TRAJ_TOKEN}")
    elif setup == "text_history":
        if actions is None:
            raise InputError("the text_history setup needs the actions")
        parts.append(history_text(actions))
    if instruction:
        parts.append(f"Instruction: {instruction}")
    if last_action is not None:
        parts.append(f"Last action: {_SPOKEN[int(last_action)]}.")
    parts.append(question)
    return "\n".join(parts)


def chat(tokenizer, text: str, answer: str | None = None) -> str:
    """Chat-formatted prompt (up to the assistant's turn); plain text when no template."""
    if getattr(tokenizer, "chat_template", None):
        kwargs = {}
        try:
            return tokenizer.apply_chat_template([{"role": "user", "content": text}], tokenize=False,
                                                 add_generation_prompt=True, enable_thinking=False, **kwargs)
        except TypeError:
            return tokenizer.apply_chat_template([{"role": "user", "content": text}], tokenize=False,
                                                 add_generation_prompt=True)
    return f"User: {text}\nAssistant:"


__all__ = ["SETUPS", "ACTION_NAMES", "chat", "history_text", "user_text"]
