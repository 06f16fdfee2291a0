"""Tiny randomly initialised language models for the bridge tests (no downloads)."""

import numpy as np
import torch

from bitnav.bridge.backends import LanguageModel, qwen3_tokenizer


def tiny_llama(hidden=32, seed=0) -> LanguageModel:
    from transformers import LlamaConfig, LlamaForCausalLM

    tok = qwen3_tokenizer()
    torch.manual_seed(seed)
    cfg = LlamaConfig(vocab_size=len(tok), hidden_size=hidden, intermediate_size=2 * hidden, num_hidden_layers=2,
                      num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=512,
                      pad_token_id=tok.pad_token_id, eos_token_id=tok.eos_token_id)
    return LanguageModel("tiny-llama", "causal", LlamaForCausalLM(cfg), tok).freeze()


def tiny_qwen3vl_config(tok, hidden=32):
    from transformers import Qwen3VLConfig

    ids = tok.convert_tokens_to_ids
    return Qwen3VLConfig(
        text_config=dict(vocab_size=len(tok), hidden_size=hidden, intermediate_size=2 * hidden, num_hidden_layers=2,
                         num_attention_heads=4, num_key_value_heads=2, head_dim=8, max_position_embeddings=1024,
                         rope_scaling={"rope_type": "default", "mrope_section": [2, 1, 1], "mrope_interleaved": True}),
        vision_config=dict(depth=1, hidden_size=32, intermediate_size=64, num_heads=4, out_hidden_size=hidden,
                           patch_size=16, spatial_merge_size=2, temporal_patch_size=2, num_position_embeddings=64,
                           deepstack_visual_indexes=[0]),
        image_token_id=ids("<|image_pad|>"), video_token_id=ids("<|video_pad|>"),
        vision_start_token_id=ids("<|vision_start|>"), vision_end_token_id=ids("<|vision_end|>"))


def tiny_qwen3vl(seed=0) -> LanguageModel:
    from transformers import Qwen3VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    tok = qwen3_tokenizer()
    torch.manual_seed(seed)
    model = Qwen3VLForConditionalGeneration(tiny_qwen3vl_config(tok))
    proc = Qwen2VLImageProcessorPil(patch_size=16, merge_size=2, temporal_patch_size=2,
                                    min_pixels=32 * 32, max_pixels=64 * 64)
    return LanguageModel("tiny-qwen3-vl", "qwen3vl", model, tok, image_processor=proc).freeze()


def random_image(seed=0, size=64):
    from PIL import Image

    return Image.fromarray((np.random.default_rng(seed).random((size, size, 3)) * 255).astype("uint8"))
