"""Fixtures shared by every test suite.

Keep this file small: a fixture belongs here only when unit, contract and integration tests all
use it. Suite-specific helpers live in that suite's own conftest.py or test module.
"""
