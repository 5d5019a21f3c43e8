"""3D-TLA and its baselines: tactile-language-action policies trained on the scenes' demonstrations."""
