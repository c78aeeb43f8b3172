"""What every layer may use, standing below both `app.core` and `app.vision`: `geo` (the one
haversine, the database's spacing). Imports nothing from `app`."""
