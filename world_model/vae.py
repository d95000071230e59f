"""A VAE on normalised (s, a) whose negative ELBO p(s, a) scores how far a pair lies from the data manifold.

"U-Net-like skips" are dense skips that keep the bottleneck (input into every encoder layer, latent into every
decoder layer), so the decoder cannot copy its input past the latent. p is scored at the posterior mean.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


class VAE(nn.Module):
    input_dim: int  # obs_dim + action_dim
    latent_dim: int
    hidden_dim: int = 750

    def setup(self):
        self.enc = [nn.Dense(self.hidden_dim), nn.Dense(self.hidden_dim)]
        self.mu = nn.Dense(self.latent_dim)
        self.log_std = nn.Dense(self.latent_dim)
        self.dec = [nn.Dense(self.hidden_dim), nn.Dense(self.hidden_dim)]
        self.out = nn.Dense(self.input_dim)

    def encode(self, x):
        h = x
        for layer in self.enc:
            h = nn.relu(layer(jnp.concatenate([h, x], -1)))
        return self.mu(h), jnp.clip(self.log_std(h), -8.0, 4.0)

    def decode(self, z):
        h = z
        for layer in self.dec:
            h = nn.relu(layer(jnp.concatenate([h, z], -1)))
        return self.out(h)

    def __call__(self, x, key=None):
        """Reconstruction, posterior mean and log-std; `key` samples z, None decodes the mean."""
        mu, log_std = self.encode(x)
        z = mu if key is None else mu + jnp.exp(log_std) * jax.random.normal(key, mu.shape)
        return self.decode(z), mu, log_std


def kl_to_standard_normal(mu, log_std):
    return 0.5 * jnp.sum(mu**2 + jnp.exp(2 * log_std) - 1.0 - 2 * log_std, axis=-1)


def vae_loss(model: VAE, params, x, key, kl_weight: float):
    recon, mu, log_std = model.apply(params, x, key)
    rec = jnp.sum((recon - x) ** 2, axis=-1)
    kl = kl_to_standard_normal(mu, log_std)
    return jnp.mean(rec + kl_weight * kl), {"vae_recon": rec.mean(), "vae_kl": kl.mean()}


def negative_elbo(model: VAE, params, x, kl_weight: float):
    """p(s, a): reconstruction error at the posterior mean plus the weighted KL."""
    recon, mu, log_std = model.apply(params, x)
    return jnp.sum((recon - x) ** 2, axis=-1) + kl_weight * kl_to_standard_normal(mu, log_std)
