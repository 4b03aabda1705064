"""Gamma exchange between drones; chosen by URL scheme (see base.py)."""
