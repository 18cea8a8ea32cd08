"""Filled by a later spine issue (see README: Roadmap)."""
