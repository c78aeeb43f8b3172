"""What every layer may use, standing below both `app.core` and `app.vision`: `geo` (the one
haversine, the database's spacing), `clock` (the one UTC timestamp). Imports nothing from
`app`."""
