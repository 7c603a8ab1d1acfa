"""Shared service runtime: config, clock, Zenoh service base, CLI helpers."""
