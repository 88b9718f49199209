"""Surrogate fitness (Eq. 5) and rank correlation (Eq. 6)."""
