"""Local features and geometric verification: `features` (the config, stored and query features,
bearings), `detection` (Mercator-band SIFT), `geometry` (matching, verification, the gate),
`robust_fit` (essential-matrix and rotation fits on bearings)."""
