"""Generated demo data: synthetic shapes and simulated crowd annotations for them."""
