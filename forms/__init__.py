"""Standalone UFL form files (compiled by ffcx; imported by the package as ufl_smooth.forms)."""
