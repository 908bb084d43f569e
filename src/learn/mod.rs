//! Learning: behaviour cloning, DPO, PPO, SAC, evaluation, the paper's hyperparameter search
//! and its active-learning pair selection.

pub mod adamw;
pub mod bc;
pub mod dpo;
pub mod eval;
pub mod ppo;
pub mod sac;
pub mod search;
pub mod select;
