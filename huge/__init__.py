"""Shared core of HuGE Crowd: wire types both the trainer and the server import, and the CLI."""

__version__ = "0.1.0"
