"""Placeholder: filled in as the fast paths move here."""
