"""IMR: iterative mode-world weighted regression for multi-agent trajectory prediction."""

__version__ = "0.1.0"
