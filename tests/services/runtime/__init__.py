"""Tests of services.runtime: settings, session helper, lifecycle, events, metrics, router."""
