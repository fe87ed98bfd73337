//! Property tests over bad input: every request type the learner decodes, every check it runs on
//! them, the configuration and scenario files, checkpoints and exported actors. Whatever the
//! bytes, the answer is a value or an error, never a panic; a refusal carries INVALID_ARGUMENT.
//! The case counts keep the whole file to a few seconds (CI runs it on every change).

use crl_learner::service::validate;
use crl_proto::v1 as pb;
use crl_shared::shield::{shield_action, Verdict};
use crl_shared::{CollisionMode, Env, EnvConfig, ScenarioRegistry};
use proptest::prelude::*;
use prost::Message;

fn config() -> ProptestConfig {
    ProptestConfig { cases: 512, failure_persistence: None, ..ProptestConfig::default() }
}

/// Floats that include every value a hostile or broken client could send.
fn any_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => -2.0f32..2.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => Just(f32::MAX),
        1 => any::<f32>(),
    ]
}

fn floats(max: usize) -> impl Strategy<Value = Vec<f32>> {
    proptest::collection::vec(any_f32(), 0..max)
}

prop_compose! {
    fn batch()(rows in 0usize..12, obs in floats(200), next_obs in floats(200), actions in floats(40),
               rewards in floats(14), labels in floats(40), ids in proptest::collection::vec(any::<u64>(), 0..14),
               terminal in proptest::collection::vec(any::<bool>(), 0..14)) -> pb::TransitionBatch {
        pb::TransitionBatch {
            policy_version: rows as u64,
            episode_ids: ids,
            obs,
            actions,
            rewards,
            next_obs,
            truncated: terminal.clone(),
            terminal,
            labels,
            demonstration: false,
        }
    }
}

prop_compose! {
    /// A consistent batch: `steps` steps of `num_envs` rows with finite values in range.
    fn consistent_batch()(steps in 1usize..4, num_envs in 1usize..4, obs_dim in 1usize..9)
        (obs in proptest::collection::vec(-5.0f32..5.0, steps * num_envs * obs_dim),
         next_obs in proptest::collection::vec(-5.0f32..5.0, steps * num_envs * obs_dim),
         actions in proptest::collection::vec(-1.0f32..=1.0, steps * num_envs * 3),
         rewards in proptest::collection::vec(-100.0f32..1.0, steps * num_envs),
         terminal in proptest::collection::vec(any::<bool>(), steps * num_envs),
         steps in Just(steps), num_envs in Just(num_envs), obs_dim in Just(obs_dim))
        -> (pb::TransitionBatch, usize, usize, usize) {
        let rows = steps * num_envs;
        let b = pb::TransitionBatch {
            policy_version: 2,
            episode_ids: (0..rows as u64).collect(),
            obs, actions, rewards, next_obs,
            truncated: vec![false; rows],
            terminal,
            labels: vec![],
            demonstration: false,
        };
        (b, steps, num_envs, obs_dim)
    }
}

/// A well-formed batch of `rows` rows, so mutations start from something that passes.
fn good_batch(rows: usize, obs_dim: usize) -> pb::TransitionBatch {
    pb::TransitionBatch {
        policy_version: 1,
        episode_ids: vec![0; rows],
        obs: vec![0.1; rows * obs_dim],
        actions: vec![0.5; rows * 3],
        rewards: vec![-1.0; rows],
        next_obs: vec![0.2; rows * obs_dim],
        terminal: vec![false; rows],
        truncated: vec![false; rows],
        labels: vec![],
        demonstration: false,
    }
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn any_transition_batch_is_split_or_refused_with_invalid_argument(b in batch(), num_envs in 1usize..5, obs_dim in 1usize..12) {
        match validate::transitions(b, 1, num_envs, obs_dim) {
            Ok(blocks) => {
                for blk in &blocks {
                    prop_assert_eq!(blk.len(), num_envs);
                    prop_assert!(blk.obs.iter().chain(&blk.next_obs).chain(&blk.actions).chain(&blk.rewards).all(|v| v.is_finite()));
                    prop_assert!(blk.actions.iter().all(|a| a.abs() <= 1.0));
                }
            }
            Err(s) => prop_assert_eq!(s.code(), tonic::Code::InvalidArgument),
        }
    }

    #[test]
    fn a_consistent_batch_splits_into_its_steps_row_for_row((b, steps, num_envs, obs_dim) in consistent_batch()) {
        let blocks = validate::transitions(b.clone(), 4, num_envs, obs_dim).unwrap();
        prop_assert_eq!(blocks.len(), steps);
        for (k, blk) in blocks.iter().enumerate() {
            let (r0, r1) = (k * num_envs, (k + 1) * num_envs);
            prop_assert_eq!(blk.worker_id, 4);
            prop_assert_eq!(&blk.obs[..], &b.obs[r0 * obs_dim..r1 * obs_dim]);
            prop_assert_eq!(&blk.next_obs[..], &b.next_obs[r0 * obs_dim..r1 * obs_dim]);
            prop_assert_eq!(&blk.actions[..], &b.actions[r0 * 3..r1 * 3]);
            prop_assert_eq!(&blk.rewards[..], &b.rewards[r0..r1]);
            prop_assert_eq!(&blk.terminal[..], &b.terminal[r0..r1]);
            prop_assert_eq!(&blk.episode_ids[..], &b.episode_ids[r0..r1]);
        }
    }

    #[test]
    fn one_bad_value_in_a_good_batch_is_always_caught(field in 0usize..4, at in 0usize..1000, v in prop_oneof![Just(f32::NAN), Just(f32::INFINITY), Just(-f32::INFINITY)]) {
        let mut b = good_batch(8, 5);
        let target = match field { 0 => &mut b.obs, 1 => &mut b.next_obs, 2 => &mut b.actions, _ => &mut b.rewards };
        let i = at % target.len();
        target[i] = v;
        let err = validate::transitions(b, 1, 4, 5).unwrap_err();
        prop_assert_eq!(err.code(), tonic::Code::InvalidArgument);
        prop_assert!(err.message().contains(&format!("[{i}] is")), "{}", err.message());
    }

    #[test]
    fn arbitrary_bytes_decode_to_a_request_or_an_error_and_validation_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let env = EnvConfig::default();
        let reg = ScenarioRegistry::default();
        let scenario = reg.get("medium").unwrap();
        if let Ok(m) = pb::WorkerMessage::decode(bytes.as_slice()) {
            match m.kind {
                Some(pb::worker_message::Kind::Transitions(b)) => { let _ = validate::transitions(b, 0, 2, 7); }
                Some(pb::worker_message::Kind::Episodes(e)) => { let _ = validate::episodes(&e); }
                _ => {}
            }
        }
        if let Ok(r) = pb::ActRequest::decode(bytes.as_slice()) {
            match r.input {
                Some(pb::act_request::Input::Observations(o)) => { let _ = validate::observations(&o, 7); }
                Some(pb::act_request::Input::Task(t)) => { let _ = validate::task(&t, &env, scenario); }
                None => {}
            }
        }
        if let Ok(r) = pb::RolloutRequest::decode(bytes.as_slice()) {
            if let Some(t) = r.task { let _ = validate::task(&t, &env, scenario); }
        }
        let _ = pb::GetPolicyRequest::decode(bytes.as_slice());
        let _ = pb::WatchPolicyRequest::decode(bytes.as_slice());
        let _ = pb::StatusRequest::decode(bytes.as_slice());
    }

    /// Any task the validation accepts, still or moving, tip or whole-body rule, with any action
    /// a policy can give (tanh's range) and any margin of 0 to 5 cm: the served shield
    /// answers with a finite action in [-1, 1], and an action it keeps comes back as it was.
    #[test]
    fn the_shield_answers_any_accepted_task_with_an_action_in_range(
        q in proptest::array::uniform3(-4.0f64..=16.0), goal in proptest::array::uniform2(-0.3f64..0.4),
        obstacles in proptest::collection::vec((-0.26f64..0.36, -0.21f64..0.41, -0.02f64..0.02, -0.02f64..0.02), 3),
        proposed in proptest::array::uniform3(-1.0f32..=1.0), moving in any::<bool>(), body in any::<bool>(),
        margin in prop_oneof![Just(0.0), 0.0f64..0.05]) {
        let reg = ScenarioRegistry::default();
        let scenario = reg.get(if moving { "hard-moving" } else { "hard" }).unwrap();
        let env_cfg = EnvConfig { collision: if body { CollisionMode::Body } else { CollisionMode::Tip }, ..EnvConfig::default() };
        // Still obstacles carry no velocity (a velocity there is refused, which another test checks).
        let moves = f64::from(u8::from(moving));
        let obstacles = obstacles.iter().map(|&(x, y, vx, vy)| pb::Obstacle { x, y, vx: vx * moves, vy: vy * moves }).collect();
        let task = pb::Task { curvatures: q.to_vec(), goal_x: goal[0], goal_y: goal[1], obstacles };
        // Most draws are accepted (moving obstacles a little outside the motion box are not);
        // proptest fails the test if too few are.
        let accepted = validate::task(&task, &env_cfg, scenario);
        prop_assume!(accepted.is_ok());
        let episode = accepted.unwrap();
        let mut env = Env::new(env_cfg, scenario.clone(), 0).unwrap();
        env.reset_to(episode);
        let (action, verdict) = shield_action(&env, proposed, margin);
        prop_assert!(action.iter().all(|a| a.is_finite() && (-1.0..=1.0).contains(a)), "{action:?}");
        if verdict == Verdict::Kept {
            prop_assert_eq!(action, proposed);
        }
    }

    #[test]
    fn any_observation_batch_is_accepted_only_when_its_size_and_values_fit(rows in 0u32..6000, values in floats(64), obs_dim in 1usize..16) {
        let o = pb::Observations { rows, values };
        match validate::observations(&o, obs_dim) {
            Ok(n) => {
                prop_assert_eq!(n * obs_dim, o.values.len());
                prop_assert!(o.values.iter().all(|v| v.is_finite()));
            }
            Err(s) => prop_assert_eq!(s.code(), tonic::Code::InvalidArgument),
        }
    }

    #[test]
    fn any_episode_summary_is_accepted_only_when_finite_with_a_known_status(ret in prop_oneof![Just(f64::NAN), Just(f64::INFINITY), -1e9f64..1e9], status in "success|collision|timeout|running|") {
        let e = pb::EpisodeSummaries { episodes: vec![pb::EpisodeSummary { episode_id: 1, episode_return: ret, length: 3, status: status.clone() }] };
        let ok = ret.is_finite() && ["success", "collision", "timeout"].contains(&status.as_str());
        prop_assert_eq!(validate::episodes(&e).is_ok(), ok);
    }

    #[test]
    fn config_and_scenario_text_parses_or_is_refused(text in "\\PC{0,200}") {
        let _ = crl_learner::TrainConfig::from_toml_str(&text);
        let _ = EnvConfig::from_toml_str(&text);
        let _ = ScenarioRegistry::default().load_toml_str(&text);
    }

    #[test]
    fn a_valid_config_with_one_field_replaced_parses_or_names_the_problem(line in 0usize..40, value in prop_oneof![
        Just("-1".to_string()), Just("nan".to_string()), Just("inf".to_string()), Just("1e300".to_string()),
        Just("\"x\"".to_string()), Just("[]".to_string()), Just("0".to_string()), Just("18446744073709551615".to_string()),
    ]) {
        let text = toml::to_string(&crl_learner::TrainConfig::default()).unwrap();
        let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
        let keyed: Vec<usize> = (0..lines.len()).filter(|i| lines[*i].contains(" = ")).collect();
        let i = keyed[line % keyed.len()];
        let key = lines[i].split(" = ").next().unwrap().to_string();
        lines[i] = format!("{key} = {value}");
        // Either it is a valid value for that field, or the error names the field.
        if let Err(e) = crl_learner::TrainConfig::from_toml_str(&lines.join("\n")) {
            prop_assert!(e.contains(&key), "the error for `{key} = {value}` does not name it: {e}");
        }
    }

    #[test]
    fn a_damaged_exported_actor_loads_or_is_refused(cut in 0usize..4000, flip in 0usize..4000, byte in any::<u8>()) {
        let mut bytes = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../policies/easy.safetensors")).unwrap();
        let f = flip % bytes.len();
        bytes[f] ^= byte;
        bytes.truncate(bytes.len() - cut.min(bytes.len()));
        let _ = crl_shared::export::ExportedActor::from_bytes(&bytes);
    }
}

/// A small real learner checkpoint (fresh A1 networks, an empty replay).
fn small_checkpoint() -> &'static [u8] {
    static BYTES: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    BYTES.get_or_init(|| {
        let cfg: crl_learner::TrainConfig = crl_learner::TrainConfig::from_toml_str(
            "scenario = \"medium\"\n[ddpg]\nactor_architecture = \"A1\"\ncritic_architecture = \"A1\"\n[schedule]\nreplay_capacity = 64\nmin_replay = 8\n",
        )
        .unwrap();
        let scenario = ScenarioRegistry::default().get("medium").unwrap().clone();
        let snap = crl_learner::service::fresh(cfg, vec![scenario]).unwrap();
        crl_learner::checkpoint::learner_to_bytes(&snap.cfg, &snap.scenarios, &snap.core, &snap.progress).unwrap()
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, failure_persistence: None, ..ProptestConfig::default() })]

    /// Any one byte changed in a checkpoint's data section is caught (a parse error or the
    /// checksum); a change in its JSON header either fails to parse or changes nothing.
    #[test]
    fn any_changed_byte_in_a_checkpoint_is_caught(at in any::<usize>(), byte in 1u8..=255) {
        let good = small_checkpoint();
        let header_end = 8 + u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
        let mut bytes = good.to_vec();
        let i = at % bytes.len();
        bytes[i] ^= byte;
        if crl_learner::checkpoint::learner_from_bytes(&bytes).is_ok() {
            prop_assert!(i < header_end, "byte {i} (data starts at {header_end}) changed and the checkpoint still loaded");
        }
    }

    #[test]
    fn a_cut_checkpoint_is_refused(keep in any::<usize>()) {
        let good = small_checkpoint();
        let n = keep % good.len();
        prop_assert!(crl_learner::checkpoint::learner_from_bytes(&good[..n]).is_err());
    }
}

#[test]
fn an_oversized_batch_is_refused_before_it_is_split() {
    let rows = validate::MAX_BATCH_ROWS + 4;
    let err = validate::transitions(good_batch(rows, 2), 1, 4, 2).unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert!(err.message().contains("at most"), "{}", err.message());
}
