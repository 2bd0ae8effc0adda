"""The network of a tiny ``cpu`` preset for tests: 4-channel ResNets on quarter-size images, one 32-wide
decoder layer, 20 diffusion steps (about a second per training epoch on the tiny dataset)."""

TINY_NETWORK = {
    "encoder_width": 4,
    "image_scale": 0.25,
    "latent_dim": 16,
    "n_layers": 1,
    "d_model": 32,
    "n_heads": 2,
    "ffn_mult": 2,
    "train_timesteps": 20,
    "inference_steps": 4,
}
