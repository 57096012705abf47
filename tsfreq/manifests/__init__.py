"""Operators from timeline to manifests: Sample_f, Valid_m, contracts, writing, hashing, verifying."""
