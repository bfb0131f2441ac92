"""Shared foundations: errors, SE(2) geometry, configs, manifests, atomic I/O, executors.

This package imports nothing else of cddrive's (a test says so).
"""
