"""Encoders: the text-encoder protocol, CLIP (image and text, open_clip), the oracle encoder, and the one
weights resolver with its offline behaviour."""
