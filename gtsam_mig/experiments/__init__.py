"""Reproductions of the papers' experiments, each runnable by one command."""
