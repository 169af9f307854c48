"""The StructSplat network: geometry encoder, camera head, semantic and texture encoders, decoder."""
