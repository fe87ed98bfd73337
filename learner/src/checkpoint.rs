//! Checkpoints: the whole state of a local run in one safetensors file, so `crl train --resume`
//! continues exactly where a run stopped (bit for bit in the deterministic local mode).
//!
//! Tensors: `actor.*`, `critic.*`, `actor_target.*`, `critic_target.*`, `worker_actor.*` (the
//! network the worker was acting with), `actor_opt.{m,v}.*` and `critic_opt.{m,v}.*` (Adam
//! moments), `replay.{obs,actions,rewards,next_obs,discount}` (the filled part of the replay).
//! Metadata (JSON strings): `format`, `config`, `scenario`, `progress`, `sample_rng`,
//! `update_credit`, `worker_state`, `actor_opt_t`, `critic_opt_t`, `replay_inserts`,
//! `nstep_pending` (steps held back for n-step targets), `cloned`, `actor_frozen_until`,
//! `demo_inserts` (with tensors `demos.*`, the demonstrations kept for behaviour cloning),
//! `scenarios` (only for a run across several: the list, whose first is `scenario`).
//! TD3 adds `critic2.*`, `critic2_target.*`, `critic2_opt.{m,v}.*`, `critic2_opt_t` and
//! `td3_noise_rng` (the target-smoothing noise stream; SAC's policy noise). SAC has those and
//! `sac.log_std_raw`, `sac.log_alpha`, `sac_std_opt.{m,v}`, `sac_alpha_opt.{m,v}`,
//! `sac_std_opt_t` and `sac_alpha_opt_t`.
//!
//! `checksum` is a CRC-32 over every tensor and every other metadata entry, so a flipped bit is
//! refused like a torn file (files from before it existed load without one). Writing, keeping
//! the last K and falling back to an older file are `checkpoint_store`'s job.

use std::collections::HashMap;

use anyhow::{anyhow, bail, Context, Result};
use candle_core::{Device, Tensor};
use crl_rollout_worker::WorkerState;
use crl_shared::export::{from_safetensors, to_safetensors, NamedTensor};
use crl_shared::inference::MlpInference;
use crl_shared::network::{Mlp, MlpWeights};
use crl_shared::seeds::RngState;
use crl_shared::Scenario;

use crate::checkpoint_store::CheckpointStore;
use crate::config::{LearnerKind, TrainConfig};
use crate::core::LearnerCore;
use crate::ddpg::{network_specs, Ddpg};
use crate::optim::AdamState;
use crate::trainer::{Progress, Trainer, WORKER_ID};

/// Format tag of a checkpoint.
pub const CHECKPOINT_FORMAT: &str = "continuum-rl.checkpoint.v1";

fn net_tensors(prefix: &str, net: &Mlp) -> Result<Vec<NamedTensor>> {
    Ok(weight_tensors(prefix, net.to_weights()?))
}

fn weight_tensors(prefix: &str, w: MlpWeights) -> Vec<NamedTensor> {
    w.tensors.into_iter().map(|(n, s, v)| (format!("{prefix}.{n}"), s, v)).collect()
}

fn adam_tensors(prefix: &str, net: &Mlp, st: &AdamState) -> Vec<NamedTensor> {
    let mut out = Vec::new();
    for (i, (name, var)) in net.named_vars().into_iter().enumerate() {
        out.push((format!("{prefix}.m.{name}"), var.dims().to_vec(), st.m[i].clone()));
        out.push((format!("{prefix}.v.{name}"), var.dims().to_vec(), st.v[i].clone()));
    }
    out
}

/// The part of a checkpoint every learner has: networks, targets, Adam moments, replay, labels,
/// sampling RNG, counters. `format` tells a local run's file from a gRPC learner's.
fn core_parts(
    format: &str,
    cfg: &TrainConfig,
    scenarios: &[Scenario],
    core: &LearnerCore,
    progress: &Progress,
) -> Result<(Vec<NamedTensor>, HashMap<String, String>)> {
    let first = scenarios.first().ok_or_else(|| anyhow!("a run trains at least one scenario"))?;
    let a = &core.agent;
    let (at, ct) = a.targets();
    let (aopt, copt) = a.optimiser_states();
    let mut tensors = Vec::new();
    tensors.extend(net_tensors("actor", a.actor())?);
    tensors.extend(net_tensors("critic", a.critic())?);
    tensors.extend(net_tensors("actor_target", at)?);
    tensors.extend(net_tensors("critic_target", ct)?);
    tensors.extend(adam_tensors("actor_opt", a.actor(), &aopt));
    tensors.extend(adam_tensors("critic_opt", a.critic(), &copt));
    let mut meta = HashMap::new();
    if let Some(twin) = a.twin() {
        tensors.extend(net_tensors("critic2", &twin.critic)?);
        tensors.extend(net_tensors("critic2_target", &twin.target)?);
        let st = twin.opt.state();
        tensors.extend(adam_tensors("critic2_opt", &twin.critic, &st));
        meta.insert("critic2_opt_t".into(), st.t.to_string());
        meta.insert("td3_noise_rng".into(), serde_json::to_string(&RngState::of(&twin.rng))?);
    }
    if let Some(sac) = a.sac() {
        let parts = [
            ("log_std_raw", &sac.log_std_raw, "sac_std_opt", &sac.std_opt),
            ("log_alpha", &sac.log_alpha, "sac_alpha_opt", &sac.alpha_opt),
        ];
        for (name, var, prefix, opt) in parts {
            let st = opt.state();
            tensors.push((format!("sac.{name}"), var.dims().to_vec(), var.as_tensor().flatten_all()?.to_vec1()?));
            tensors.push((format!("{prefix}.m"), var.dims().to_vec(), st.m[0].clone()));
            tensors.push((format!("{prefix}.v"), var.dims().to_vec(), st.v[0].clone()));
            meta.insert(format!("{prefix}_t"), st.t.to_string());
        }
    }
    // The other DAgger students: their actors, policies and actor optimisers (their critics
    // never train, so the fresh core's stand).
    for (k, student) in core.students.iter().enumerate() {
        let p = format!("student{}.", k + 1);
        let (opt, _) = student.optimiser_states();
        tensors.extend(net_tensors(&format!("{p}actor"), student.actor())?);
        tensors.extend(net_tensors(&format!("{p}actor_target"), student.targets().0)?);
        tensors.extend(adam_tensors(&format!("{p}actor_opt"), student.actor(), &opt));
        meta.insert(format!("{p}actor_opt_t"), opt.t.to_string());
        meta.insert(format!("{p}updates"), student.updates().to_string());
    }
    if !core.students.is_empty() {
        meta.insert("student_turn".into(), core.turn.to_string());
    }
    let (replay, inserts) = core.replay.snapshot();
    tensors.extend(replay);
    let demo_inserts = match &core.demos {
        Some(d) => {
            let (demo, n) = d.snapshot();
            tensors.extend(demo.into_iter().map(|(name, s, v)| (name.replacen("replay.", "demos.", 1), s, v)));
            n
        }
        None => 0,
    };
    meta.insert("format".to_string(), format.to_string());
    meta.insert("config".into(), serde_json::to_string(cfg)?);
    meta.insert("scenario".into(), serde_json::to_string(first)?);
    if scenarios.len() > 1 {
        // A mix saves its whole list too (its first is `scenario`, which older readers read).
        meta.insert("scenarios".into(), serde_json::to_string(scenarios)?);
    }
    meta.insert("progress".into(), serde_json::to_string(progress)?);
    meta.insert("sample_rng".into(), serde_json::to_string(&RngState::of(&core.sample_rng))?);
    meta.insert("actor_opt_t".into(), aopt.t.to_string());
    meta.insert("critic_opt_t".into(), copt.t.to_string());
    meta.insert("replay_inserts".into(), inserts.to_string());
    meta.insert("samples".into(), core.samples.to_string());
    meta.insert("cloned".into(), core.cloned.to_string());
    meta.insert("demo_inserts".into(), demo_inserts.to_string());
    meta.insert("actor_frozen_until".into(), core.agent.actor_frozen_until.to_string());
    Ok((tensors, meta))
}

/// CRC-32 over the metadata (sorted, `checksum` left out) and the tensors (sorted by name: name,
/// shape, little-endian values), as lowercase hex.
fn content_checksum(tensors: &[NamedTensor], meta: &HashMap<String, String>) -> String {
    let mut h = crc32fast::Hasher::new();
    let mut field = |b: &[u8]| {
        h.update(&(b.len() as u64).to_le_bytes());
        h.update(b);
    };
    let mut keys: Vec<&String> = meta.keys().filter(|k| *k != "checksum").collect();
    keys.sort();
    for k in keys {
        field(k.as_bytes());
        field(meta[k].as_bytes());
    }
    let mut order: Vec<&NamedTensor> = tensors.iter().collect();
    order.sort_by(|a, b| a.0.cmp(&b.0));
    let mut buf = Vec::with_capacity(1 << 16);
    for (name, shape, values) in order {
        field(name.as_bytes());
        let dims: Vec<u8> = shape.iter().flat_map(|d| (*d as u64).to_le_bytes()).collect();
        field(&dims);
        for chunk in values.chunks(1 << 14) {
            buf.clear();
            buf.extend(chunk.iter().flat_map(|v| v.to_le_bytes()));
            field(&buf);
        }
    }
    format!("{:08x}", h.finalize())
}

/// Seals a checkpoint: adds its checksum and serialises it.
fn encode(tensors: &[NamedTensor], mut meta: HashMap<String, String>) -> Result<Vec<u8>> {
    meta.insert("checksum".into(), content_checksum(tensors, &meta));
    to_safetensors(tensors, meta).map_err(|e| anyhow!(e))
}

/// A decoded checkpoint file: its tensors by name and its metadata.
struct Parts {
    tensors: Vec<NamedTensor>,
    meta: HashMap<String, String>,
}

impl Parts {
    /// The scenarios saved: a mix's list, or the one `scenario`.
    fn scenarios(&self) -> Result<Vec<Scenario>> {
        if self.meta.contains_key("scenarios") {
            let mix: Vec<Scenario> = self.json("scenarios")?;
            if mix.is_empty() {
                return Err(anyhow!("checkpoint `scenarios` is empty"));
            }
            Ok(mix)
        } else {
            Ok(vec![self.json("scenario")?])
        }
    }

    fn decode(bytes: &[u8], format: &str) -> Result<Self> {
        let (tensors, meta) = from_safetensors(bytes).map_err(|e| anyhow!(e))?;
        if let Some(want) = meta.get("checksum") {
            let got = content_checksum(&tensors, &meta);
            if &got != want {
                return Err(anyhow!("checksum mismatch (file says {want}, content gives {got}): the file is corrupt"));
            }
        }
        let parts = Self { tensors, meta };
        let found = parts.get("format")?;
        if found != format {
            return Err(anyhow!("checkpoint format is {found:?}, expected {format:?}"));
        }
        Ok(parts)
    }

    fn get(&self, k: &str) -> Result<&str> {
        self.meta.get(k).map(String::as_str).ok_or_else(|| anyhow!("checkpoint metadata `{k}` is missing"))
    }

    fn u64(&self, k: &str) -> Result<u64> {
        self.get(k)?.parse().with_context(|| format!("checkpoint `{k}`"))
    }

    fn json<T: serde::de::DeserializeOwned>(&self, k: &str) -> Result<T> {
        serde_json::from_str(self.get(k)?).with_context(|| format!("checkpoint `{k}`"))
    }

    fn lookup(&self, name: &str) -> Option<(Vec<usize>, Vec<f32>)> {
        self.tensors.iter().find(|t| t.0 == name).map(|t| (t.1.clone(), t.2.clone()))
    }

    fn net(&self, prefix: &str, spec: &crl_shared::network::MlpSpec) -> Result<Mlp> {
        Mlp::from_tensors(spec.clone(), &format!("{prefix}."), |n| {
            self.lookup(n).and_then(|(s, v)| Tensor::from_vec(v, s.as_slice(), &Device::Cpu).ok())
        })
        .map_err(|e| anyhow!("checkpoint: {e}"))
    }

    fn adam(&self, prefix: &str, net: &Mlp) -> Result<AdamState> {
        let mut st = AdamState { m: vec![], v: vec![], t: self.u64(&format!("{prefix}_t"))? };
        for (name, _) in net.named_vars() {
            for (which, dst) in [("m", &mut st.m), ("v", &mut st.v)] {
                let key = format!("{prefix}.{which}.{name}");
                dst.push(self.lookup(&key).ok_or_else(|| anyhow!("checkpoint tensor `{key}` is missing"))?.1);
            }
        }
        Ok(st)
    }

    /// SAC's parameters and their optimisers' moments.
    fn sac_state(&self, cfg: &TrainConfig, act_dim: usize) -> Result<crate::sac::SacState> {
        let tensor = |name: &str, shape: &[usize]| -> Result<Vec<f32>> {
            let (s, v) = self.lookup(name).ok_or_else(|| anyhow!("checkpoint tensor `{name}` is missing"))?;
            if s != shape {
                bail!("checkpoint tensor `{name}` has shape {s:?}, expected {shape:?}");
            }
            Ok(v)
        };
        let (std_shape, alpha_shape) = ([1, act_dim], [1, 1]);
        let raw = Tensor::from_vec(tensor("sac.log_std_raw", &std_shape)?, &std_shape[..], &Device::Cpu)?;
        let alpha = Tensor::from_vec(tensor("sac.log_alpha", &alpha_shape)?, &alpha_shape[..], &Device::Cpu)?;
        let mut sac = crate::sac::SacState::from_tensors(cfg.sac, raw, alpha, cfg.ddpg.actor_optim)?;
        let crate::sac::SacState { std_opt, alpha_opt, .. } = &mut sac;
        for (prefix, shape, opt) in [("sac_std_opt", &std_shape[..], std_opt), ("sac_alpha_opt", &alpha_shape[..], alpha_opt)] {
            let st = AdamState {
                m: vec![tensor(&format!("{prefix}.m"), shape)?],
                v: vec![tensor(&format!("{prefix}.v"), shape)?],
                t: self.u64(&format!("{prefix}_t"))?,
            };
            opt.restore(st).map_err(|e| anyhow!("checkpoint `{prefix}`: {e}"))?;
        }
        Ok(sac)
    }

    /// Restores the common part into `core` (made fresh for the checkpoint's config); returns
    /// the counters.
    fn restore_core(&self, cfg: &TrainConfig, core: &mut LearnerCore) -> Result<Progress> {
        let (actor_spec, critic_spec) = network_specs(&cfg.ddpg, core.replay.obs_dim(), core.replay.act_dim());
        let actor = self.net("actor", &actor_spec)?;
        let critic = self.net("critic", &critic_spec)?;
        let targets = (self.net("actor_target", &actor_spec)?, self.net("critic_target", &critic_spec)?);
        let aopt = self.adam("actor_opt", &actor)?;
        let copt = self.adam("critic_opt", &critic)?;
        let progress: Progress = self.json("progress")?;
        let mut agent = Ddpg::from_networks(cfg.ddpg.clone(), actor, critic, Some(targets))?;
        agent.restore_optimisers(aopt, copt, progress.updates).map_err(|e| anyhow!("checkpoint: {e}"))?;
        if cfg.learner.has_twin_critic() {
            let critic2 = self.net("critic2", &critic_spec)?;
            let target2 = self.net("critic2_target", &critic_spec)?;
            let opt2 = self.adam("critic2_opt", &critic2)?;
            let rng: RngState = self.json("td3_noise_rng")?;
            let rng = rng.restore().map_err(|e| anyhow!("checkpoint `td3_noise_rng`: {e}"))?;
            let twin_cfg = if cfg.learner == LearnerKind::Sac { crate::sac::SacConfig::twin_config() } else { cfg.td3 };
            agent = agent.with_twin(twin_cfg, critic2, target2, rng)?;
            agent.restore_twin_optimiser(opt2).map_err(|e| anyhow!("checkpoint: {e}"))?;
        }
        if cfg.learner == LearnerKind::Sac {
            agent = agent.with_sac_state(self.sac_state(cfg, core.replay.act_dim())?)?;
        }
        agent.actor_frozen_until = self.u64("actor_frozen_until")?;
        core.agent = agent;
        for (k, slot) in core.students.iter_mut().enumerate() {
            let p = format!("student{}.", k + 1);
            let actor = self.net(&format!("{p}actor"), &actor_spec)?;
            let target = self.net(&format!("{p}actor_target"), &actor_spec)?;
            let opt = self.adam(&format!("{p}actor_opt"), &actor)?;
            let (critic, critic_target) = (slot.critic().deep_clone()?, slot.targets().1.deep_clone()?);
            let (_, critic_opt) = slot.optimiser_states();
            let mut student = Ddpg::from_networks(cfg.ddpg.clone(), actor, critic, Some((target, critic_target)))?;
            student.restore_optimisers(opt, critic_opt, self.u64(&format!("{p}updates"))?).map_err(|e| anyhow!("checkpoint: {e}"))?;
            *slot = student;
        }
        if !core.students.is_empty() {
            core.turn = self.u64("student_turn")?;
        }
        core.replay.restore(self.u64("replay_inserts")?, |n| self.lookup(n)).map_err(|e| anyhow!("checkpoint: {e}"))?;
        let rng: RngState = self.json("sample_rng")?;
        core.sample_rng = rng.restore().map_err(|e| anyhow!("checkpoint: {e}"))?;
        core.cloned = self.get("cloned")?.parse().context("checkpoint `cloned`")?;
        // Older checkpoints did not record it; it only paces the rate limiter.
        core.samples = self.meta.get("samples").and_then(|s| s.parse().ok()).unwrap_or(0);
        if let Some(d) = core.demos.as_mut() {
            let n = self.u64("demo_inserts")?;
            d.restore(n, |name| self.lookup(&name.replacen("replay.", "demos.", 1)))
                .map_err(|e| anyhow!("checkpoint demonstrations: {e}"))?;
        }
        Ok(progress)
    }
}

/// The tensor prefix of the worker's `k`-th acting network (0: the actor).
fn worker_member_prefix(k: usize) -> String {
    match k {
        0 => "worker_actor".into(),
        k => format!("worker_actor{k}"),
    }
}

/// Serialises the trainer's whole state.
pub fn to_bytes(t: &Trainer) -> Result<Vec<u8>> {
    let (mut tensors, mut meta) = core_parts(CHECKPOINT_FORMAT, &t.cfg, t.scenarios(), &t.core, &t.progress)?;
    // The acting ensemble's rest (`schedule.workers_act_with_mean`) after the actor, so a
    // checkpoint without it reads as the actor alone.
    let members: Vec<_> = t.worker.members().collect();
    for (k, member) in members.iter().enumerate() {
        tensors.extend(weight_tensors(&worker_member_prefix(k), member.to_weights()));
    }
    meta.insert("worker_members".into(), members.len().to_string());
    meta.insert("update_credit".into(), serde_json::to_string(&t.update_credit)?);
    meta.insert("worker_state".into(), serde_json::to_string(&t.worker.state())?);
    meta.insert("nstep_pending".into(), t.core.nstep.get(&WORKER_ID).map(|n| n.state_json()).unwrap_or_else(|| "[]".into()));
    encode(&tensors, meta)
}

/// Rebuilds a trainer from checkpoint bytes, validating every part.
pub fn from_bytes(bytes: &[u8]) -> Result<Trainer> {
    let parts = Parts::decode(bytes, CHECKPOINT_FORMAT)?;
    let cfg: TrainConfig = parts.json("config")?;
    let scenarios = parts.scenarios()?;
    let mut trainer = Trainer::mixed(cfg.clone(), scenarios)?;
    trainer.progress = parts.restore_core(&cfg, &mut trainer.core)?;
    let (actor_spec, _) = network_specs(&cfg.ddpg, trainer.core.replay.obs_dim(), trainer.core.replay.act_dim());
    let member_count = if parts.meta.contains_key("worker_members") { parts.u64("worker_members")? } else { 1 };
    if member_count == 0 || member_count > 1 + trainer.core.students.len() as u64 {
        return Err(anyhow!("checkpoint `worker_members` is {member_count}; this run has {} students", 1 + trainer.core.students.len()));
    }
    let members = (0..member_count as usize)
        .map(|k| Ok(MlpInference::from_mlp(&parts.net(&worker_member_prefix(k), &actor_spec)?)?))
        .collect::<Result<Vec<_>>>()?;
    let ws: WorkerState = parts.json("worker_state")?;
    trainer.worker.restore(ws, members).map_err(|e| anyhow!("checkpoint: {e}"))?;
    trainer.update_credit = parts.json("update_credit")?;
    trainer
        .core
        .nstep_for(WORKER_ID, cfg.worker.num_envs)
        .restore_json(parts.get("nstep_pending")?)
        .map_err(|e| anyhow!("checkpoint: {e}"))?;
    Ok(trainer)
}

/// Format tag of a gRPC learner's checkpoint (no worker state: workers are other processes).
pub const LEARNER_CHECKPOINT_FORMAT: &str = "continuum-rl.learner-checkpoint.v1";

/// What the gRPC learner saves and resumes: the core and its counters. Steps that remote workers
/// had in flight, and their half-filled n-step queues, are not part of it; reconnecting workers
/// start new episodes.
pub struct LearnerSnapshot {
    /// The run's configuration.
    pub cfg: TrainConfig,
    /// The scenarios it trains (one, or a mix).
    pub scenarios: Vec<Scenario>,
    /// Replay, labels and the agent.
    pub core: LearnerCore,
    /// Counters.
    pub progress: Progress,
}

/// Serialises a gRPC learner's state.
pub fn learner_to_bytes(cfg: &TrainConfig, scenarios: &[Scenario], core: &LearnerCore, progress: &Progress) -> Result<Vec<u8>> {
    let (tensors, meta) = core_parts(LEARNER_CHECKPOINT_FORMAT, cfg, scenarios, core, progress)?;
    encode(&tensors, meta)
}

/// Rebuilds a gRPC learner's state from checkpoint bytes.
pub fn learner_from_bytes(bytes: &[u8]) -> Result<LearnerSnapshot> {
    let parts = Parts::decode(bytes, LEARNER_CHECKPOINT_FORMAT)?;
    let cfg: TrainConfig = parts.json("config")?;
    cfg.validate().map_err(|e| anyhow!("checkpoint `config`: {e}"))?;
    let scenarios = parts.scenarios()?;
    let obs_dim = crl_shared::observation::ObservationLayout::new(&cfg.env, scenarios[0].obstacle_count()).dim();
    let mut core = LearnerCore::new(&cfg, obs_dim)?;
    let progress = parts.restore_core(&cfg, &mut core)?;
    Ok(LearnerSnapshot { cfg, scenarios, core, progress })
}

/// File stem of a local run's checkpoints in its run directory.
pub const LOCAL_STEM: &str = "checkpoint";
/// File stem of a gRPC learner's checkpoints in its run directory.
pub const LEARNER_STEM: &str = "learner-checkpoint";

/// Loads the newest usable local-run checkpoint in `store` (falling back past corrupt ones).
pub fn load(store: &CheckpointStore) -> Result<Trainer> {
    match store.load_newest(from_bytes)? {
        Some((t, _)) => Ok(t),
        None => Err(anyhow!("no checkpoint to resume from: {} does not exist", store.newest_path().display())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ddpg::DdpgConfig;
    use crate::trainer::TrainObserver;
    use crl_shared::network::Architecture;
    use crl_shared::ScenarioRegistry;

    struct Quiet;
    impl TrainObserver for Quiet {}

    pub(crate) fn tiny_config() -> TrainConfig {
        let mut cfg = TrainConfig {
            scenario: "medium".into(),
            seed: 3,
            ddpg: DdpgConfig {
                actor_architecture: Architecture::A1,
                critic_architecture: Architecture::A1,
                batch_size: 16,
                ..DdpgConfig::default()
            },
            ..TrainConfig::default()
        };
        cfg.worker.num_envs = 2;
        cfg.schedule.min_replay = 40;
        cfg.schedule.replay_capacity = 64; // small, so the ring wraps before the checkpoint
        cfg.schedule.publish_every = 3;
        cfg.env.max_steps = 30;
        cfg.worker.demo_steps = 30;
        cfg.schedule.bc_updates = 5;
        cfg.schedule.critic_warmup_updates = 3;
        cfg.ddpg.bc_weight = 1.0;
        cfg
    }

    /// A trainer of `tiny_config` on medium after `steps` steps.
    fn trained(steps: usize) -> Trainer {
        trained_with(tiny_config(), steps)
    }

    fn trained_with(cfg: TrainConfig, steps: usize) -> Trainer {
        let scenarios = ScenarioRegistry::default().get_mix(&cfg.scenario).unwrap();
        let mut t = Trainer::mixed(cfg, scenarios).unwrap();
        for _ in 0..steps {
            t.step(&mut Quiet).unwrap();
        }
        t
    }

    fn actor_values(t: &Trainer) -> Vec<f32> {
        t.core.agent.actor().to_weights().unwrap().tensors.into_iter().flat_map(|(_, _, v)| v).collect()
    }

    #[test]
    fn resuming_a_checkpoint_gives_the_same_next_updates_as_an_uninterrupted_run() {
        resumes_bit_for_bit(tiny_config());
    }

    /// TD3's second critic, its target and optimiser and its noise stream are in the checkpoint
    /// too (odd update counts, so the delayed actor step falls differently on each side of it).
    #[test]
    fn a_td3_run_resumes_bit_for_bit_too() {
        let mut cfg = tiny_config();
        cfg.learner = crate::config::LearnerKind::Td3;
        cfg.td3.policy_delay = 3;
        resumes_bit_for_bit(cfg);
    }

    /// SAC's second critic, its noise stream, the policy's spread, the temperature and their
    /// optimisers are in the checkpoint too.
    #[test]
    fn a_sac_run_resumes_bit_for_bit_too() {
        let mut cfg = tiny_config();
        cfg.learner = crate::config::LearnerKind::Sac;
        cfg.ddpg.bc_weight = 0.0;
        cfg.validate().unwrap();
        resumes_bit_for_bit(cfg);
    }

    /// Acting on a second thread beside the updates is a fixed schedule too: two fresh runs agree
    /// bit for bit, a resumed one continues bit for bit, and it runs the updates the sequential
    /// schedule runs, one env step later.
    #[test]
    fn a_run_that_acts_while_it_learns_is_reproducible_and_resumes_bit_for_bit() {
        let mut cfg = tiny_config();
        cfg.schedule.overlap_acting = true;
        let a = trained_with(cfg.clone(), 45);
        let b = trained_with(cfg.clone(), 45);
        assert_eq!(a.progress, b.progress);
        assert_eq!(actor_values(&a), actor_values(&b));
        let sequential = trained_with(tiny_config(), 45);
        assert_eq!(sequential.progress.env_steps, a.progress.env_steps);
        let behind = sequential.progress.updates - a.progress.updates;
        assert!(
            a.progress.updates > 0 && behind <= cfg.worker.num_envs as u64,
            "{} vs {}",
            a.progress.updates,
            sequential.progress.updates
        );
        resumes_bit_for_bit(cfg);
    }

    /// A run across a mix saves the whole list, and each instance goes on in its own scenario.
    #[test]
    fn a_run_across_scenarios_resumes_bit_for_bit_in_the_same_scenarios() {
        let mut cfg = tiny_config();
        cfg.scenario = "hard+easy".into();
        cfg.env.obstacle_slots = 3;
        let a = trained_with(cfg.clone(), 20);
        let b = from_bytes(&to_bytes(&a).unwrap()).unwrap();
        let names = |t: &Trainer| t.scenarios().iter().map(|s| s.name.clone()).collect::<Vec<_>>();
        assert_eq!(names(&b), ["hard", "easy"]);
        let counts: Vec<usize> = b.worker.state().envs.envs.iter().map(|e| e.episode.obstacles.len()).collect();
        assert_eq!(counts, [3, 1], "instance 0 runs hard, instance 1 easy");
        resumes_bit_for_bit(cfg);
    }

    /// A gRPC learner's checkpoint keeps a mix too; one with an empty list is refused.
    #[test]
    fn a_learner_checkpoint_keeps_the_mix_it_trains() {
        let mut cfg = tiny_config();
        cfg.scenario = "free+easy".into();
        cfg.env.obstacle_slots = 1;
        let mix = ScenarioRegistry::default().get_mix(&cfg.scenario).unwrap();
        let snap = crate::service::fresh(cfg, mix.clone()).unwrap();
        let bytes = learner_to_bytes(&snap.cfg, &snap.scenarios, &snap.core, &snap.progress).unwrap();
        assert_eq!(learner_from_bytes(&bytes).unwrap().scenarios, mix);
        let (tensors, mut meta) = from_safetensors(&bytes).unwrap();
        meta.remove("checksum");
        meta.insert("scenarios".into(), "[]".into());
        let err = learner_from_bytes(&to_safetensors(&tensors, meta).unwrap()).err().unwrap().to_string();
        assert!(err.contains("`scenarios` is empty"), "{err}");
        let mut unslotted = tiny_config();
        unslotted.scenario = "free+easy".into();
        let err = crate::service::fresh(unslotted, mix).err().unwrap().to_string();
        assert!(err.contains("env.obstacle_slots"), "{err}");
    }

    /// A DAgger run of three students keeps each student's actor, policy and optimiser and
    /// whose turn is next.
    #[test]
    fn a_dagger_run_of_three_students_resumes_bit_for_bit() {
        resumes_bit_for_bit(three_students_config());
    }

    /// The same with the worker acting as the students' mean: the checkpoint keeps the three
    /// networks the worker acts with (published every third update, so not always the
    /// students' current policies).
    #[test]
    fn a_dagger_run_acting_with_the_students_mean_resumes_bit_for_bit() {
        let mut cfg = three_students_config();
        cfg.schedule.workers_act_with_mean = true;
        assert_eq!(trained_with(cfg.clone(), 45).worker.members().count(), 3);
        // The gRPC learner's workers receive one actor: it refuses the setting, not drops it.
        let mix = ScenarioRegistry::default().get_mix(&cfg.scenario).unwrap();
        let err = crate::service::fresh(cfg.clone(), mix).err().unwrap().to_string();
        assert!(err.contains("workers_act_with_mean") && err.contains("local mode"), "{err}");
        resumes_bit_for_bit(cfg);
    }

    fn three_students_config() -> TrainConfig {
        let mut cfg = tiny_config();
        cfg.learner = crate::config::LearnerKind::Dagger;
        cfg.ddpg.bc_weight = 0.0;
        cfg.schedule.bc_updates = 0;
        cfg.schedule.critic_warmup_updates = 0;
        cfg.worker.demonstrator = crl_rollout_worker::Demonstrator::Oracle;
        cfg.worker.label_actions = true;
        cfg.worker.oracle.grid_step = 0.5;
        cfg.schedule.policy_average_tau = 0.25;
        cfg.schedule.students = 3;
        cfg.validate().unwrap();
        cfg
    }

    fn resumes_bit_for_bit(cfg: TrainConfig) {
        let (twin, sac) = (cfg.learner.has_twin_critic(), cfg.learner == crate::config::LearnerKind::Sac);
        let mut a = trained_with(cfg, 45);
        assert_eq!(a.core.agent.twin().is_some(), twin);
        assert_eq!(a.core.agent.sac().is_some(), sac);
        assert!(a.progress.updates > 0 && a.core.replay.inserts() > a.core.replay.capacity() as u64);
        let bytes = to_bytes(&a).unwrap();
        let mut b = from_bytes(&bytes).unwrap();
        assert_eq!(actor_values(&a), actor_values(&b));
        let acting = |t: &Trainer| t.worker.members().map(MlpInference::to_weights).collect::<Vec<_>>();
        assert_eq!(acting(&a), acting(&b), "the networks the worker acts with");
        for _ in 0..5 {
            a.step(&mut Quiet).unwrap();
            b.step(&mut Quiet).unwrap();
        }
        assert_eq!(a.progress, b.progress);
        assert_eq!(acting(&a), acting(&b));
        assert_eq!(actor_values(&a), actor_values(&b), "bit-identical actors after resuming");
        let policies = |t: &Trainer| t.core.policies().into_iter().map(|m| m.to_weights().unwrap()).collect::<Vec<_>>();
        assert_eq!(policies(&a).len(), a.cfg.schedule.students);
        assert_eq!(policies(&a), policies(&b), "every student's policy");
        for (sa, sb) in a.core.students.iter().zip(&b.core.students) {
            assert_eq!(sa.actor().to_weights().unwrap(), sb.actor().to_weights().unwrap());
            assert_eq!(sa.optimiser_states().0, sb.optimiser_states().0);
        }
        let (ca, cb) = (a.core.agent.critic().to_weights().unwrap(), b.core.agent.critic().to_weights().unwrap());
        assert_eq!(ca, cb);
        if let (Some(ta), Some(tb)) = (a.core.agent.twin(), b.core.agent.twin()) {
            assert_eq!(ta.critic.to_weights().unwrap(), tb.critic.to_weights().unwrap());
            assert_eq!(ta.target.to_weights().unwrap(), tb.target.to_weights().unwrap());
        }
        if let (Some(sa), Some(sb)) = (a.core.agent.sac(), b.core.agent.sac()) {
            let values = |s: &crate::sac::SacState| {
                let v = |t: &candle_core::Var| t.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                (v(&s.log_std_raw), v(&s.log_alpha), s.std_opt.state(), s.alpha_opt.state())
            };
            assert_eq!(values(sa), values(sb), "SAC's spread, temperature and their optimisers");
            assert_ne!(sa.alpha().unwrap(), 0.2, "the temperature has moved");
        }
    }

    #[test]
    fn a_corrupt_or_foreign_checkpoint_is_refused_with_a_reason() {
        let a = trained(25);
        let bytes = to_bytes(&a).unwrap();
        let err = from_bytes(&bytes[..bytes.len() / 2]).err().unwrap().to_string();
        assert!(err.contains("safetensors"), "{err}");
        let (mut tensors, mut meta) = from_safetensors(&bytes).unwrap();
        meta.remove("checksum"); // so the edits below reach the checks after it
        meta.insert("format".into(), "something-else".into());
        assert!(from_bytes(&to_safetensors(&tensors, meta.clone()).unwrap()).err().unwrap().to_string().contains("format"));
        meta.insert("format".into(), CHECKPOINT_FORMAT.into());
        // One student, so one acting network at most; a checkpoint from before the ensemble
        // (no count) reads as the actor alone.
        for bad in ["0", "2"] {
            meta.insert("worker_members".into(), bad.into());
            let err = from_bytes(&to_safetensors(&tensors, meta.clone()).unwrap()).err().unwrap().to_string();
            assert!(err.contains("worker_members") && err.contains(bad), "{err}");
        }
        meta.remove("worker_members");
        assert!(from_bytes(&to_safetensors(&tensors, meta.clone()).unwrap()).is_ok());
        tensors.retain(|t| t.0 != "critic.l1.bias");
        let err = from_bytes(&to_safetensors(&tensors, meta).unwrap()).err().unwrap().to_string();
        assert!(err.contains("critic.l1.bias"), "{err}");
    }

    #[test]
    fn a_flipped_value_fails_the_checksum() {
        let a = trained(25);
        let bytes = to_bytes(&a).unwrap();
        assert!(from_bytes(&bytes).is_ok());
        // Flip one bit in the last value of the data section: still valid safetensors.
        let mut bad = bytes.clone();
        let last = bad.len() - 1;
        bad[last] ^= 0x01;
        let err = from_bytes(&bad).err().unwrap().to_string();
        assert!(err.contains("checksum mismatch"), "{err}");
    }
}
