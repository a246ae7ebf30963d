"""Helpers the test modules share (tests import no other test module)."""
