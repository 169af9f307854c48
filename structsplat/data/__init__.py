"""Datasets of scenes on disk for training and evaluation."""
