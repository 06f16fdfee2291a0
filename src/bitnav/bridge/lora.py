"""LoRA adapters on the frozen language model (``peft``), for tasks the projector alone cannot learn.

The language model's own weights stay frozen and bit-identical; low-rank adapters on the
attention projections are the only new language-model weights. They are saved apart from
the model (``adapter_config.json`` + ``adapter_model.safetensors``, the ``peft`` layout).
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from .backends import LanguageModel

DEFAULT_TARGETS = ("q_proj", "v_proj")


def add_lora(lm: LanguageModel, rank: int = 8, alpha: int = 16, targets=DEFAULT_TARGETS) -> LanguageModel:
    """Wrap ``lm.model`` with LoRA adapters (in place); returns ``lm``."""
    try:
        from peft import LoraConfig, get_peft_model
    except ImportError:
        raise InputError("LoRA needs the peft package (pip install 'bitnav[lm]')") from None
    if rank < 1 or alpha <= 0:
        raise InputError(f"LoRA rank must be >= 1 and alpha > 0, got {rank}, {alpha}")
    lm.freeze()
    lm.model = get_peft_model(lm.model, LoraConfig(r=rank, lora_alpha=alpha, target_modules=list(targets),
                                                   lora_dropout=0.0, bias="none"))
    return lm


def save_lora(lm: LanguageModel, folder: str | Path) -> None:
    lm.model.save_pretrained(str(folder))


def load_lora(lm: LanguageModel, folder: str | Path) -> LanguageModel:
    """Attach saved adapters to a loaded language model (frozen, for inference)."""
    from peft import PeftModel

    folder = Path(folder)
    if not (folder / "adapter_config.json").exists():
        raise InputError(f"{folder}: no adapter_config.json (not a LoRA adapter folder)")
    lm.freeze()
    lm.model = PeftModel.from_pretrained(lm.model, str(folder), is_trainable=False)
    return lm


def load_lora_weights(lm: LanguageModel, folder: str | Path) -> LanguageModel:
    """Copy saved adapter weights into adapters added by :func:`add_lora` (they stay trainable):
    the warm start of a continued run."""
    from peft import set_peft_model_state_dict
    from safetensors.torch import load_file

    weights = Path(folder) / "adapter_model.safetensors"
    if not weights.exists():
        raise InputError(f"{folder}: no adapter_model.safetensors (not a LoRA adapter folder)")
    result = set_peft_model_state_dict(lm.model, load_file(str(weights)))
    if getattr(result, "unexpected_keys", None):
        raise InputError(f"{folder}: adapter weights for other layers ({result.unexpected_keys[0]}, ...)")
    return lm
