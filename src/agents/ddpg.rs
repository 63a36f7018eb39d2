//! DDPG, DDPG(min-Q) and MPG: TD3 with its tricks switched off — policy delay 1, no target
//! smoothing — as SB3 defines DDPG. DDPG has one critic; DDPG(min-Q) two and the min of their
//! targets, the actor following critic 1 (paper, eq. ddpg_min_q_policy_update); MPG one critic
//! plus the protester and the moderate target (paper, Algorithm 1 with d = 1 and no smoothing).
//! The differences are all config values (`default_config`): this file only names the preset.
//! With one critic SB3's "sum of MSEs" is DDPG's plain MSE.

/// The DDPG family runs on the TD3 update with delay 1 and smoothing off.
pub type Ddpg = super::td3::Td3;
