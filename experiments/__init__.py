"""Thin entry points reproducing the paper's studies (``python -m experiments.<study>``)."""
