//! Learning: behaviour cloning, DPO, PPO, SAC, evaluation.

pub mod bc;
pub mod dpo;
pub mod eval;
pub mod ppo;
pub mod sac;
pub mod select;
