//! One decision for one scene: ask the provider (or the rules), validate, fall back to the
//! rules' vector on any rejection; and what a decision becomes (advice, log record).

use crate::client::{CallLimits, CallOutcome, Provider, ask};
use crate::prompt::{Road, Template};
use crate::scene::Scene;
use crate::validate::Rejection;
use corra_core::Params;
use serde_json::{Value, json};
use shm_types::{
    ADVICE_FALLBACK, ADVICE_LLM, ADVICE_RULES, DETAIL_LEN, LambdaAdvice, LambdaEntry,
    MAX_OBSTACLES, REASON_NO_LLM_CONFIGURED, REASON_OK, SCHEMA_VERSION, fixed_ascii,
};
use std::time::Duration;

/// Everything a decision needs, fixed at start-up.
#[derive(Debug, Clone)]
pub struct Decider {
    pub params: Params,
    pub road: Road,
    pub template: Template,
    /// `None`: the `rules` provider.
    pub provider: Option<Provider>,
    pub limits: CallLimits,
}

/// A decision and everything known about how it was made.
#[derive(Debug, Clone)]
pub struct Decision {
    pub scene: Scene,
    /// The published vector (LLM's or rules'), in scene order.
    pub lambdas: Vec<(u32, i8)>,
    /// `ADVICE_*`, `REASON_*`, detail text.
    pub source: u32,
    pub reason: u32,
    pub detail: String,
    /// The rules' vector for this scene.
    pub rules: Vec<(u32, i8)>,
    /// The LLM call, when one was made.
    pub call: Option<CallOutcome>,
    /// The verdict on the LLM answer (`Ok` also for rules decisions).
    pub verdict: Result<(), Rejection>,
    /// The controller library's feasibility check of the LLM's valid vector (logged and
    /// counted; the controller makes the safety decision).
    pub llm_check: Option<Result<(), String>>,
    pub decided_ns: u64,
}

impl Decision {
    pub fn latency(&self) -> Option<Duration> {
        self.call.as_ref().map(|c| c.latency)
    }
}

impl Decider {
    pub fn provider_name(&self) -> &str {
        self.provider.as_ref().map_or("rules", |p| p.name.as_str())
    }

    pub fn decide(&self, scene: &Scene) -> Decision {
        let rules = scene.rules_lambdas(&self.params);
        let Some(provider) = &self.provider else {
            return Decision {
                scene: scene.clone(),
                lambdas: rules.clone(),
                source: ADVICE_RULES,
                reason: REASON_NO_LLM_CONFIGURED,
                detail: "rules".to_string(),
                rules,
                call: None,
                verdict: Ok(()),
                llm_check: None,
                decided_ns: shm_types::ipc::monotonic_ns(),
            };
        };
        if scene.obstacles.is_empty() {
            // Nothing to ask about: the empty vector, without a query.
            return Decision {
                scene: scene.clone(),
                lambdas: Vec::new(),
                source: ADVICE_RULES,
                reason: REASON_OK,
                detail: "no obstacles".to_string(),
                rules,
                call: None,
                verdict: Ok(()),
                llm_check: None,
                decided_ns: shm_types::ipc::monotonic_ns(),
            };
        }
        let prompt = self.template.render(&self.road, scene);
        let ids = scene.ids();
        let call = ask(provider, &self.limits, &prompt, &ids);
        let decided_ns = shm_types::ipc::monotonic_ns();
        match &call.result {
            Ok(d) => {
                let lambdas = d.lambdas.clone();
                let check = scene.check(&self.params, &lambdas);
                Decision {
                    scene: scene.clone(),
                    lambdas,
                    source: ADVICE_LLM,
                    reason: REASON_OK,
                    detail: provider.cfg.model.clone(),
                    rules,
                    verdict: Ok(()),
                    llm_check: Some(check),
                    call: Some(call),
                    decided_ns,
                }
            }
            Err(r) => Decision {
                scene: scene.clone(),
                lambdas: rules.clone(),
                source: ADVICE_FALLBACK,
                reason: r.kind.reason_code(),
                detail: format!("{}: {}", r.kind.name(), r.detail),
                rules,
                verdict: Err(r.clone()),
                llm_check: None,
                call: Some(call),
                decided_ns,
            },
        }
    }
}

/// The advice for a decision (`seq`/`heartbeat_ns` are set at each publication).
pub fn advice(d: &Decision, decision_seq: u64) -> LambdaAdvice {
    let mut a = LambdaAdvice {
        schema: SCHEMA_VERSION,
        decision_seq,
        frame_seq: d.scene.frame_seq,
        vicon_frame: d.scene.vicon_frame,
        decided_ns: d.decided_ns,
        source: d.source,
        reason: d.reason,
        detail: fixed_ascii::<DETAIL_LEN>(&d.detail),
        ..LambdaAdvice::default()
    };
    for (slot, (id, l)) in a
        .entries
        .iter_mut()
        .zip(d.lambdas.iter().take(MAX_OBSTACLES))
    {
        *slot = LambdaEntry {
            obstacle_id: *id,
            lambda: i32::from(*l),
        };
        a.n += 1;
    }
    a
}

fn vehicle(o: &shm_types::ObjectState) -> Value {
    json!({"id": o.id, "x": o.x, "y": o.y, "vx": o.vx, "vy": o.vy, "ax": o.ax, "ay": o.ay,
           "flags": o.flags})
}

fn pairs(v: &[(u32, i8)]) -> Value {
    Value::Array(
        v.iter()
            .map(|(id, l)| json!({"id": id, "lambda": l}))
            .collect(),
    )
}

/// The decision log record. Its strings went through the provider's redactor when the
/// answer was read; they go through it once more here, so that no field added later can
/// carry the key into the file.
pub fn log_record(d: &Decision, decider: &Decider) -> Value {
    let call = d.call.as_ref();
    let meta = call.map(|c| &c.meta);
    let mut record = json!({
        "decided_ns": d.decided_ns,
        "frame_seq": d.scene.frame_seq,
        "vicon_frame": d.scene.vicon_frame,
        "scene": {
            "n_lanes": decider.road.n_lanes,
            "lane_width": decider.road.lane_width,
            "speed_limit": decider.road.speed_limit,
            "desired_speed": decider.road.desired_speed,
            "ego": vehicle(&d.scene.ego),
            "obstacles": d.scene.obstacles.iter().map(vehicle).collect::<Vec<_>>(),
        },
        "provider": decider.provider_name(),
        "model": decider.provider.as_ref().map(|p| p.cfg.model.clone()),
        "served_model": meta.and_then(|m| m.model.clone()),
        "latency_ms": d.latency().map(|l| l.as_secs_f64() * 1e3),
        "attempts": call.map(|c| c.attempts),
        "http_status": call.and_then(|c| c.http_status),
        "prompt_tokens": meta.and_then(|m| m.prompt_tokens),
        "completion_tokens": meta.and_then(|m| m.completion_tokens),
        "finish_reason": meta.and_then(|m| m.finish_reason.clone()),
        "answer": meta.and_then(|m| m.content.clone()),
        "reasoning": call.and_then(|c| c.result.as_ref().ok()).map(|x| x.reasoning.clone()),
        "reasoning_content": meta.and_then(|m| m.reasoning_content.clone()),
        "verdict": match &d.verdict { Ok(()) => "ok", Err(r) => r.kind.name() },
        "rejection": d.verdict.as_ref().err().map(|r| r.detail.clone()),
        "llm_check": d.llm_check.as_ref().map(|c| match c { Ok(()) => "feasible".to_string(), Err(e) => e.clone() }),
        "rules": pairs(&d.rules),
        "published": pairs(&d.lambdas),
        "source": match d.source { ADVICE_LLM => "llm", ADVICE_RULES => "rules", _ => "fallback" },
    });
    if let Some(p) = &decider.provider {
        p.redactor.apply_json(&mut record);
    }
    record
}
