//! Learning: behaviour cloning so far (DPO, PPO and the rest of evaluation come next).

pub mod bc;
pub mod dpo;
pub mod eval;
pub mod ppo;
pub mod prefs;
