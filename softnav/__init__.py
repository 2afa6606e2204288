"""SoftNav: 3D scene tokens injected into a language model for embodied navigation."""

__version__ = "0.1.0"
