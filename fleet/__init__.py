"""Fleet controller: formation math, control laws, runners, recorder, analysis and CLIs."""

__version__ = "0.1.0"
