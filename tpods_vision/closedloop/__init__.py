"""Closed-loop vision-in-the-loop runs: scenario -> sense -> estimate -> control -> dynamics."""
