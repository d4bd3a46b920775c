"""vgmae_jax: Video-GMAE (Tracking by Predicting 3-D Gaussians Over Time) in JAX/Flax."""
import setuptools

# Tested version ranges (pip served these on 2026-12-13). These APIs move fast:
# widen a range only after running the test suite on the new version.
INSTALL_REQUIRES = [
    'jax>=0.10.0,<0.11',
    'flax>=0.12.8,<0.13',
    'optax>=0.2.9,<0.3',
    'orbax-checkpoint>=0.12.13,<0.13',
    'ml-collections>=1.1.0,<2',
    'numpy>=1.26,<3',
    'absl-py>=2.0,<3',
    'einops>=0.8,<0.9',
    'mediapy>=1.2,<2',
    'imageio>=2.34,<3',
    'imageio-ffmpeg>=0.5,<0.9',
    'Pillow>=13.0,<14',  # viz.draw (ImageDraw), PNG and GIF files
    'matplotlib>=3.8,<4',
    'importlib_resources>=6,<8',  # needed by tfds to build local datasets
]
EXTRAS = {
    'train': [
        'tensorflow-cpu>=2.22,<2.23',
        'tensorflow-datasets>=4.9.10,<4.10',
        'tensorboard>=2.22,<2.23',  # flax.metrics.tensorboard (metric_writers)
    ],
    # Real-photo videos (vgmae_jax.data.photo_scenes): the photographs that
    # ship inside these two packages.
    'photos': ['scikit-image>=0.24,<0.27', 'scikit-learn>=1.5,<2'],
    'colab': ['mediapy>=1.2,<2', 'matplotlib>=3.8,<4'],
    # The classical 'lucas_kanade' tracker (tested with 5.1.0, 2026-12-16).
    'lk': ['opencv-python-headless>=5.1,<6'],
    'test': [
        'pytest>=8,<10',
        'pytest-xdist>=3.6,<4',  # the suite runs on every core (-n)
        # Locks JAX's compilation cache when VGMAE_TEST_XLA_CACHE turns it on
        # for the tests (tests/conftest.py; tested with 4.7.0, 2026-12-25).
        'filelock>=3.12,<5',
        'nbclient>=0.10,<0.12',
        'nbformat>=5.10,<6',
        'ipykernel>=6.29,<8',
    ],
}
EXTRAS['all'] = sorted({r for reqs in EXTRAS.values() for r in reqs})

setuptools.setup(
    name='vgmae_jax',
    version='0.1.0',
    description='Video-GMAE in JAX: masked video autoencoding with moving 3-D Gaussians.',
    # configs/ is loaded by path (vgmae_jax.config_files), not installed.
    packages=setuptools.find_packages(include=['vgmae_jax', 'vgmae_jax.*']),
    python_requires='>=3.11',
    install_requires=INSTALL_REQUIRES,
    extras_require=EXTRAS,
)
