"""Coordinated path following (CPF) core: pure mathematics, reference simulator, traces."""

__version__ = "0.1.0"
