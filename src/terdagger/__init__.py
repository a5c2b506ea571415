"""terdagger: force-aware, human-in-the-loop imitation learning for precision insertion (TER-DAgger)."""

__version__ = "0.1.0"
