"""Experiments that combine several training runs (Table 1)."""
