"""Actors and critics used by the learners."""
