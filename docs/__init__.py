"""Documentation tooling: ``python -m docs.figures`` regenerates the README figures."""
