"""rtctl: real-time control of the Hsu & Fong (2002) inverted pendulum on a Stewart platform."""

__version__ = "0.1.0"
