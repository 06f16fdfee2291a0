"""Sec. III-E: the projector, token injection and the language-model backends."""
