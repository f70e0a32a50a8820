"""Synthetic datasets: generate, store, verify, load (``import datasets`` is this package,
not Hugging Face's; see README)."""
