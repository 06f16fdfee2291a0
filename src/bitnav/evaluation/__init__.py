"""Sec. IV: retrieval (Recall@K), probes, ablations and trajectory-QA evaluation."""
