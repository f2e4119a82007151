"""Reward math of EvoVLA, batched over environments: SAR tracking, hallucination rate, POE."""
