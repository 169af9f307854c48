"""Checkpoint sources (local paths, hf:// ids), safe loading and per-origin key remapping."""
