"""Gradient-based gain tuning for jaxmech (issue 5).

Not implemented yet: this package only reserves the name so that ``pip install`` lays out
the final structure.  Nothing here is public API.
"""
