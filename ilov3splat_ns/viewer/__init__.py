"""The Ilov3Splat query panel of the Nerfstudio viewer (`ns-train ilov3splat --vis viewer`, `ns-viewer`)."""
