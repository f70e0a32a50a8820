"""Offscreen rendering of every module's four cameras (moderngl on EGL)."""
