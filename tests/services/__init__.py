"""Tests of the robot-side services, mirroring services/."""
