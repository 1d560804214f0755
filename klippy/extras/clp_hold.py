"""[clp_hold]: holds the G-code queue during each layer's inspection (issue 14).

Placeholder for the installer's tests; the real extra replaces this file."""
