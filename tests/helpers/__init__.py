"""Helpers the tests share: real databases, real processes, a real browser, random models."""
