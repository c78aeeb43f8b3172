"""The ranking pipeline: `localize.rank_candidates` runs the stages on `candidates` (`Candidate`,
`RankOptions`, `RankedCandidate`); the stages are `rerank` (spatial), `geometric_stage`,
`rendered_stages` (blend, heading verification) and `fusion`; `confidence` is the calibrated
P(right place) of the answer."""
