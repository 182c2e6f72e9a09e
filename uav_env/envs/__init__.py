"""The environment facades over :class:`~uav_env.FleetBatch`, one module per library.

=================  ==========================================================================
module             what it holds
=================  ==========================================================================
``pettingzoo``     ``UavParallelEnv``, ``parallel_env()``, ``env()`` (AEC): one fleet
``gymnasium``      ``UavGymEnv`` (one fleet, centralised) and the native vector env
``sb3``            the Stable-Baselines3 ``VecEnv`` (one slot per agent), ``MixedVecEnv``
``rllib``          Ray RLlib ``MultiAgentEnv`` s and the PPO config (needs ``[rllib]``)
``torchrl``        the batched TorchRL ``FleetEnv`` and expert policies (needs ``[torchrl]``;
                   also importable as ``uav_env.torchrl``)
``registration``   the Gymnasium ids
=================  ==========================================================================

Only ``pettingzoo``, ``gymnasium`` and ``registration`` are imported with ``uav_env``; the
others import their (heavy, optional) library when first imported.
"""
