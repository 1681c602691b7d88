use super::*;
use proptest::prelude::*;
use serde_json::json;

const IDS: [u32; 3] = [1, 2, 3];

fn completion(content: Value, finish: &str) -> Vec<u8> {
    json!({
        "id": "x", "object": "chat.completion", "model": "m",
        "choices": [{"index": 0, "finish_reason": finish,
                     "message": {"role": "assistant", "content": content}}],
        "usage": {"prompt_tokens": 100, "completion_tokens": 20}
    })
    .to_string()
    .into_bytes()
}

fn kind(body: &[u8]) -> Result<Vec<(u32, i8)>, RejectKind> {
    validate_completion(body, &IDS, OutputMode::JsonSchema)
        .0
        .map(|d| d.lambdas)
        .map_err(|r| r.kind)
}

fn answer(entries: Value) -> Value {
    Value::String(json!({"lambdas": entries, "reasoning": "r"}).to_string())
}

#[test]
fn good_answer_in_any_order_is_returned_in_id_order() {
    let body = completion(
        answer(json!([{"id": 3, "lambda": -1}, {"id": 1, "lambda": 1}, {"id": 2, "lambda": 1}])),
        "stop",
    );
    let (r, meta) = validate_completion(&body, &IDS, OutputMode::JsonSchema);
    let d = r.unwrap();
    assert_eq!(d.lambdas, vec![(1, 1), (2, 1), (3, -1)]);
    assert_eq!(d.reasoning, "r");
    assert_eq!(meta.prompt_tokens, Some(100));
    assert_eq!(meta.completion_tokens, Some(20));
}

#[test]
fn each_defect_has_its_own_reason() {
    let e = |l: Value| completion(answer(l), "stop");
    assert_eq!(
        kind(&e(json!([{"id": 1, "lambda": 1}, {"id": 2, "lambda": 1}]))),
        Err(RejectKind::WrongCount)
    );
    assert_eq!(
        kind(&e(
            json!([{"id": 1, "lambda": 1}, {"id": 2, "lambda": 1}, {"id": 99, "lambda": 1}])
        )),
        Err(RejectKind::UnknownId)
    );
    assert_eq!(
        kind(&e(
            json!([{"id": 1, "lambda": 1}, {"id": 1, "lambda": 1}, {"id": 2, "lambda": 1}])
        )),
        Err(RejectKind::DuplicateId)
    );
    for bad in [
        json!(0),
        json!(2),
        json!(1.0),
        json!(1.5),
        json!("+1"),
        json!(null),
        json!(-2),
    ] {
        assert_eq!(
            kind(&e(
                json!([{"id": 1, "lambda": bad}, {"id": 2, "lambda": 1}, {"id": 3, "lambda": 1}])
            )),
            Err(RejectKind::BadValue),
            "{bad}"
        );
    }
    assert_eq!(
        kind(&e(json!([{"id": "1", "lambda": 1}]))),
        Err(RejectKind::Shape)
    );
    assert_eq!(
        kind(&completion(json!("{\"lambda\": [1, 1, -1]}"), "stop")),
        Err(RejectKind::Shape)
    );
    assert_eq!(
        kind(&completion(json!("lambda = [1, 1, -1]"), "stop")),
        Err(RejectKind::NotJson)
    );
    assert_eq!(kind(&completion(json!(""), "stop")), Err(RejectKind::Blank));
    assert_eq!(
        kind(&completion(json!("  \n"), "stop")),
        Err(RejectKind::Blank)
    );
    assert_eq!(
        kind(&completion(Value::Null, "stop")),
        Err(RejectKind::Blank)
    );
    assert_eq!(
        kind(&completion(json!("{\"lambdas\": [{\"id\""), "length")),
        Err(RejectKind::Truncated)
    );
    assert_eq!(
        kind(&completion(json!("x"), "content_filter")),
        Err(RejectKind::FinishReason)
    );
    assert_eq!(kind(b"<html>502</html>"), Err(RejectKind::BadBody));
    assert_eq!(kind(b"{\"choices\": []}"), Err(RejectKind::BadBody));
}

#[test]
fn refusal_is_rejected_even_with_content() {
    let body = json!({"choices": [{"finish_reason": "stop", "message": {
        "content": null, "refusal": "I can't help with that."}}]});
    assert_eq!(kind(body.to_string().as_bytes()), Err(RejectKind::Refusal));
}

#[test]
fn reasoning_content_is_kept_for_the_log_but_not_used() {
    // DeepSeek reasoner: the chain of thought says one thing, the answer another.
    let body = json!({"model": "deepseek-reasoner", "choices": [{"finish_reason": "stop", "message": {
        "reasoning_content": "{\"lambdas\": [{\"id\": 1, \"lambda\": -1}]}",
        "content": json!({"lambdas": [{"id": 1, "lambda": 1}, {"id": 2, "lambda": -1}, {"id": 3, "lambda": -1}], "reasoning": "ok"}).to_string()
    }}]});
    let (r, meta) = validate_completion(body.to_string().as_bytes(), &IDS, OutputMode::JsonObject);
    assert_eq!(r.unwrap().lambdas, vec![(1, 1), (2, -1), (3, -1)]);
    assert!(meta.reasoning_content.unwrap().contains("lambda"));
    // And reasoning_content alone (blank content) is not an answer.
    let body = json!({"choices": [{"finish_reason": "stop", "message": {
        "reasoning_content": "{\"lambdas\": [{\"id\": 1, \"lambda\": 1}, {\"id\": 2, \"lambda\": 1}, {\"id\": 3, \"lambda\": 1}]}",
        "content": ""}}]});
    assert_eq!(kind(body.to_string().as_bytes()), Err(RejectKind::Blank));
}

#[test]
fn fences_are_stripped_and_prose_only_accepted_in_text_mode() {
    let obj = json!({"lambdas": [{"id": 1, "lambda": 1}, {"id": 2, "lambda": 1}, {"id": 3, "lambda": -1}]}).to_string();
    let fenced = format!("```json\n{obj}\n```");
    assert!(validate_content(&fenced, &IDS, OutputMode::JsonObject).is_ok());
    let prose = format!("Sure! Here it is: {obj} Hope this helps.");
    assert_eq!(
        validate_content(&prose, &IDS, OutputMode::JsonObject).map_err(|r| r.kind),
        Err(RejectKind::NotJson)
    );
    assert!(validate_content(&prose, &IDS, OutputMode::Text).is_ok());
}

#[test]
fn no_obstacles_means_an_empty_vector() {
    let d = validate_content(
        "{\"lambdas\": [], \"reasoning\": \"\"}",
        &[],
        OutputMode::JsonSchema,
    )
    .unwrap();
    assert!(d.lambdas.is_empty());
}

/// The independent statement of "valid": a permutation of the ids, each value +-1.
fn is_valid_vector(entries: &[(i64, i64)], ids: &[u32]) -> bool {
    let mut seen: Vec<u32> = Vec::new();
    for &(id, l) in entries {
        let Ok(id) = u32::try_from(id) else {
            return false;
        };
        if !ids.contains(&id) || seen.contains(&id) || !(l == 1 || l == -1) {
            return false;
        }
        seen.push(id);
    }
    seen.len() == ids.len()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn arbitrary_content_never_panics_and_only_valid_vectors_pass(
        content in "\\PC{0,300}",
        finish in prop_oneof![Just("stop"), Just("length"), Just("content_filter")],
        mode in prop_oneof![Just(OutputMode::JsonSchema), Just(OutputMode::JsonObject), Just(OutputMode::Text)],
    ) {
        let body = json!({"choices": [{"finish_reason": finish, "message": {"content": content}}]}).to_string();
        let (r, _) = validate_completion(body.as_bytes(), &IDS, mode);
        if let Ok(d) = r {
            let mut got: Vec<u32> = d.lambdas.iter().map(|(i, _)| *i).collect();
            got.sort_unstable();
            prop_assert_eq!(got, IDS.to_vec());
            prop_assert!(d.lambdas.iter().all(|(_, l)| *l == 1 || *l == -1));
        }
    }

    #[test]
    fn arbitrary_bytes_never_panic(body in proptest::collection::vec(any::<u8>(), 0..400)) {
        let _ = validate_completion(&body, &IDS, OutputMode::Text);
    }

    #[test]
    fn structured_answers_pass_exactly_when_valid(
        entries in proptest::collection::vec((-1i64..6, -3i64..4), 0..6),
        n_ids in 0usize..5,
    ) {
        let ids: Vec<u32> = (1..=n_ids as u32).collect();
        let arr: Vec<Value> = entries.iter().map(|(i, l)| json!({"id": i, "lambda": l})).collect();
        let content = json!({"lambdas": arr, "reasoning": "p"}).to_string();
        let r = validate_content(&content, &ids, OutputMode::JsonSchema);
        prop_assert_eq!(r.is_ok(), is_valid_vector(&entries, &ids), "{:?} {:?} {:?}", entries, ids, r);
        if let Ok(d) = r {
            for (id, l) in &d.lambdas {
                prop_assert!(entries.contains(&(*id as i64, *l as i64)));
            }
        }
    }

    #[test]
    fn mutated_good_answers_never_pass_invalid_vectors(
        cut in 0usize..200,
        insert in "\\PC{0,8}",
    ) {
        let good = json!({"lambdas": [{"id": 1, "lambda": 1}, {"id": 2, "lambda": -1}, {"id": 3, "lambda": 1}], "reasoning": "x"}).to_string();
        let at = (0..=cut.min(good.len())).rev().find(|i| good.is_char_boundary(*i)).unwrap_or(0);
        let mut s = good.clone();
        s.insert_str(at, &insert);
        if let Ok(d) = validate_content(&s, &IDS, OutputMode::Text) {
            prop_assert_eq!(d.lambdas.len(), 3);
            prop_assert!(d.lambdas.iter().all(|(_, l)| *l == 1 || *l == -1));
        }
    }
}
