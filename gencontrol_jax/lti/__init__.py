"""Continuous-time analysis and design of linear loops (exact LTI evaluation)."""
