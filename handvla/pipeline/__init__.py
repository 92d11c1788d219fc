"""Orchestration of video -> episodes: per-video stages with caching and resume, manifest, executors."""
