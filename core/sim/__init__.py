"""Closed-loop simulator (numpy, policy-agnostic): log playback, scripted drivers, external policies."""
