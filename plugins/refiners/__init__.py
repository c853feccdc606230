"""Refiners: per-frame corrections learnt with the field (framework/core/contracts.py Refiner)."""
