"""Group-aware batches (Sec. III-B) and the encoder training loop."""
