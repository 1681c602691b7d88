//! The prompt: a user-editable template with `{placeholders}`, filled from the scene and the
//! road parameters, and the JSON schema of the answer.
//!
//! Template syntax: `{name}` is replaced by the value of placeholder `name`; `{{` and `}}`
//! are literal braces. An unknown placeholder or an unclosed `{` is refused when the
//! template is loaded, naming the placeholder and its line, so a typo cannot reach a query.

use crate::scene::Scene;
use corra_core::Params;
use serde_json::{Value, json};
use std::fmt::Write as _;

/// The built-in template (`prompts/lambda.txt`).
pub const BUILTIN_TEMPLATE: &str = include_str!("../../prompts/lambda.txt");

/// Placeholders a template may use.
pub const PLACEHOLDERS: &[&str] = &[
    "n_lanes",
    "lane_width",
    "road_width",
    "half_road_width",
    "speed_limit",
    "desired_speed",
    "ego",
    "obstacles",
    "n_obstacles",
    "ids",
    "example",
];

/// A template that cannot be used.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TemplateError {
    #[error("cannot read prompt template {path}: {message}")]
    Read { path: String, message: String },
    #[error(
        "prompt template line {line}: unknown placeholder {{{name}}}, expected one of {expected} (write {{{{ and }}}} for literal braces)"
    )]
    Unknown {
        line: usize,
        name: String,
        expected: String,
    },
    #[error(
        "prompt template line {line}: unclosed '{{', expected {{name}} or {{{{ for a literal brace"
    )]
    Unclosed { line: usize },
    #[error("prompt template line {line}: single '}}', expected }}}} for a literal brace")]
    StrayClose { line: usize },
}

#[derive(Debug, Clone, PartialEq, Eq)]
enum Piece {
    Text(String),
    Var(usize),
}

/// A parsed template.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Template {
    pieces: Vec<Piece>,
}

impl Template {
    /// `path` empty: the built-in template; else the file.
    pub fn load(path: &str) -> Result<Self, TemplateError> {
        if path.is_empty() {
            return Self::parse(BUILTIN_TEMPLATE);
        }
        let text = std::fs::read_to_string(path).map_err(|e| TemplateError::Read {
            path: path.to_string(),
            message: e.to_string(),
        })?;
        Self::parse(&text)
    }

    pub fn parse(text: &str) -> Result<Self, TemplateError> {
        let mut pieces = Vec::new();
        let mut buf = String::new();
        let mut line = 1;
        let mut chars = text.chars().peekable();
        while let Some(c) = chars.next() {
            match c {
                '{' if chars.peek() == Some(&'{') => {
                    chars.next();
                    buf.push('{');
                }
                '{' => {
                    let mut name = String::new();
                    let mut closed = false;
                    for d in chars.by_ref() {
                        if d == '}' {
                            closed = true;
                            break;
                        }
                        if d == '\n' || d == '{' || name.len() > 64 {
                            break;
                        }
                        name.push(d);
                    }
                    if !closed {
                        return Err(TemplateError::Unclosed { line });
                    }
                    let Some(idx) = PLACEHOLDERS.iter().position(|p| *p == name) else {
                        return Err(TemplateError::Unknown {
                            line,
                            name,
                            expected: PLACEHOLDERS
                                .iter()
                                .map(|p| format!("{{{p}}}"))
                                .collect::<Vec<_>>()
                                .join(", "),
                        });
                    };
                    if !buf.is_empty() {
                        pieces.push(Piece::Text(std::mem::take(&mut buf)));
                    }
                    pieces.push(Piece::Var(idx));
                }
                '}' if chars.peek() == Some(&'}') => {
                    chars.next();
                    buf.push('}');
                }
                '}' => return Err(TemplateError::StrayClose { line }),
                c => {
                    if c == '\n' {
                        line += 1;
                    }
                    buf.push(c);
                }
            }
        }
        if !buf.is_empty() {
            pieces.push(Piece::Text(buf));
        }
        Ok(Self { pieces })
    }

    /// The placeholders this template uses.
    pub fn uses(&self) -> Vec<&'static str> {
        let mut v: Vec<&'static str> = self
            .pieces
            .iter()
            .filter_map(|p| match p {
                Piece::Var(i) => PLACEHOLDERS.get(*i).copied(),
                Piece::Text(_) => None,
            })
            .collect();
        v.dedup();
        v
    }

    /// The prompt for a scene.
    pub fn render(&self, road: &Road, scene: &Scene) -> String {
        let mut out = String::with_capacity(2048);
        for p in &self.pieces {
            match p {
                Piece::Text(t) => out.push_str(t),
                Piece::Var(i) => out.push_str(&value(*i, road, scene)),
            }
        }
        out
    }
}

/// The road and ego facts a prompt states.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Road {
    pub n_lanes: u32,
    pub lane_width: f64,
    pub road_width: f64,
    pub speed_limit: f64,
    pub desired_speed: f64,
}

impl Road {
    pub fn from_config(c: &corra_config::Config) -> Self {
        let p = Params::from_config(c);
        Self {
            n_lanes: p.n_lanes,
            lane_width: p.lane_width,
            road_width: p.road_width,
            speed_limit: c.road.speed_limit,
            desired_speed: p.vdx,
        }
    }
}

fn num(v: f64) -> String {
    // Two decimals, no "-0.00".
    let s = format!("{v:.2}");
    if s == "-0.00" { "0.00".to_string() } else { s }
}

fn vehicle(o: &shm_types::ObjectState) -> String {
    format!(
        "x = {}, y = {}, vx = {}, vy = {}, ax = {}, ay = {}",
        num(o.x),
        num(o.y),
        num(o.vx),
        num(o.vy),
        num(o.ax),
        num(o.ay)
    )
}

/// The answer format for these ids: the real ids, schematic values (a concrete example
/// vector would hint at a decision, and small models copy it).
pub fn example_answer(ids: &[u32]) -> String {
    let entries: Vec<String> = ids
        .iter()
        .map(|id| format!("{{\"id\": {id}, \"lambda\": <1 or -1>}}"))
        .collect();
    format!(
        "{{\"lambdas\": [{}], \"reasoning\": \"<at most 30 words>\"}}",
        entries.join(", ")
    )
}

fn value(i: usize, road: &Road, scene: &Scene) -> String {
    match PLACEHOLDERS.get(i).copied().unwrap_or("") {
        "n_lanes" => road.n_lanes.to_string(),
        "lane_width" => num(road.lane_width),
        "road_width" => num(road.road_width),
        "half_road_width" => num(road.road_width / 2.0),
        "speed_limit" => num(road.speed_limit),
        "desired_speed" => num(road.desired_speed),
        "ego" => vehicle(&scene.ego),
        "obstacles" => {
            let mut s = String::new();
            for o in &scene.obstacles {
                let _ = writeln!(s, "- id {}: {}", o.id, vehicle(o));
            }
            if s.is_empty() {
                s.push_str("(none)");
            }
            s.trim_end().to_string()
        }
        "n_obstacles" => scene.obstacles.len().to_string(),
        "ids" => format!("{:?}", scene.ids()),
        "example" => example_answer(&scene.ids()),
        _ => String::new(),
    }
}

/// The JSON schema of the answer for these ids (strict mode: every property required,
/// no additional properties). Counts are also checked by the validator: providers do not
/// all enforce `minItems`/`maxItems`.
pub fn answer_schema(ids: &[u32], reasoning_max_length: Option<u32>) -> Value {
    let mut reasoning = json!({"type": "string"});
    if let (Some(m), Some(obj)) = (reasoning_max_length, reasoning.as_object_mut()) {
        obj.insert("maxLength".into(), json!(m));
    }
    json!({
        "type": "object",
        "additionalProperties": false,
        "required": ["lambdas", "reasoning"],
        "properties": {
            "lambdas": {
                "type": "array",
                "minItems": ids.len(),
                "maxItems": ids.len(),
                "items": {
                    "type": "object",
                    "additionalProperties": false,
                    "required": ["id", "lambda"],
                    "properties": {
                        "id": {"type": "integer", "enum": ids},
                        "lambda": {"type": "integer", "enum": [-1, 1]}
                    }
                }
            },
            "reasoning": reasoning
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::ObjectState;

    fn scene() -> Scene {
        let o = |id, x, y| ObjectState {
            id,
            x,
            y,
            vx: 10.0,
            ..Default::default()
        };
        Scene {
            frame_seq: 7,
            vicon_frame: 70,
            stamp_ns: 1,
            ego: ObjectState {
                x: 0.0,
                y: 2.0,
                vx: 20.0,
                ..Default::default()
            },
            obstacles: vec![o(1, 45.0, 10.0), o(2, 55.0, 6.0), o(3, 120.0, 2.0)],
        }
    }

    fn road() -> Road {
        Road::from_config(&corra_config::Config::default())
    }

    #[test]
    fn builtin_template_parses_and_uses_every_fact_the_paper_lists() {
        let t = Template::parse(BUILTIN_TEMPLATE).unwrap();
        for p in PLACEHOLDERS {
            assert!(t.uses().contains(p), "built-in template lacks {{{p}}}");
        }
        let text = t.render(&road(), &scene());
        assert!(text.contains("3 lanes of 4.00 m"), "{text}");
        assert!(text.contains("y >= 6.00"), "{text}");
        assert!(text.contains("Speed limit: 30.00 m/s"), "{text}");
        assert!(text.contains("Desired speed of the ego vehicle: 25.00 m/s"));
        assert!(
            text.contains("- id 2: x = 55.00, y = 6.00, vx = 10.00"),
            "{text}"
        );
        assert!(text.contains("[1, 2, 3]"));
        assert!(
            text.contains("json"),
            "DeepSeek JSON mode needs the word json"
        );
        assert!(
            text.contains(r#"{"lambdas": [{"id": 1, "lambda": <1 or -1>}, {"id": 2,"#),
            "{text}"
        );
    }

    #[test]
    fn braces_escape_and_errors_name_the_problem() {
        let t = Template::parse("a {{x}} {n_lanes}}}").unwrap();
        assert_eq!(t.render(&road(), &scene()), "a {x} 3}");
        match Template::parse("ok\n{lanes}") {
            Err(TemplateError::Unknown { line, name, .. }) => {
                assert_eq!((line, name.as_str()), (2, "lanes"))
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(
            Template::parse("x {ids"),
            Err(TemplateError::Unclosed { line: 1 })
        );
        assert_eq!(
            Template::parse("\n\n}"),
            Err(TemplateError::StrayClose { line: 3 })
        );
        assert!(matches!(
            Template::load("/nonexistent/corra.txt"),
            Err(TemplateError::Read { .. })
        ));
    }

    #[test]
    fn schema_lists_the_ids_and_counts() {
        let s = answer_schema(&[4, 9], None);
        assert!(s["properties"]["reasoning"].get("maxLength").is_none());
        assert_eq!(
            answer_schema(&[4], Some(99))["properties"]["reasoning"]["maxLength"],
            99
        );
        assert_eq!(s["properties"]["lambdas"]["minItems"], 2);
        assert_eq!(
            s["properties"]["lambdas"]["items"]["properties"]["id"]["enum"],
            json!([4, 9])
        );
    }

    proptest::proptest! {
        #[test]
        fn any_template_text_parses_or_errs_without_panic(s in "\\PC{0,200}") {
            if let Ok(t) = Template::parse(&s) {
                let _ = t.render(&road(), &scene());
            }
        }
    }
}
