"""`ilov3splat-lift`: the semantic cache lifted onto the Gaussians of a trained run, without optimisation
(docs/lifting.md)."""
