"""Fixtures of the ROS tests: each test gets its own rclpy Context."""

import pytest

from support.node_processes import own_context


@pytest.fixture
def context():
    """Return a fresh rclpy Context for one test; it is shut down after the test."""
    yield from own_context()
