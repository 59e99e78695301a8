"""The language side: text encoders and the joint language-shape grounding model."""
