"""Test session set-up: a private, loopback-only ROS 2 graph and headless matplotlib.

Runs before any test module imports rclpy or matplotlib; the variables are
inherited by every ROS process a test starts.
"""

import hashlib
import os

# DDS discovery stays on this host (CI also runs the tests in `unshare -n`).
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


def _domain_id() -> int:
    """Return a ROS_DOMAIN_ID in 1..100 of this pytest session's own.

    Stable for the session (pytest-xdist workers share the run's id) and
    different between sessions, so two test runs on one machine do not meet.
    PM_TEST_ROS_DOMAIN_ID overrides it.
    """
    if os.environ.get("PM_TEST_ROS_DOMAIN_ID"):
        return int(os.environ["PM_TEST_ROS_DOMAIN_ID"])
    session = os.environ.get("PYTEST_XDIST_TESTRUNUID") or str(os.getpid())
    return 1 + int(hashlib.sha256(session.encode()).hexdigest(), 16) % 100


os.environ["ROS_DOMAIN_ID"] = str(_domain_id())
os.environ["MPLBACKEND"] = "Agg"


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "ros: starts ROS 2 processes (run inside a loopback-only network namespace)")
    config.addinivalue_line("markers", "slow: takes several seconds (still in the default run)")
