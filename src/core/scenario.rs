//! Scenarios: a waypoint graph, robot starts, interest waypoints and a horizon; and their JSON Lines format.
//!
//! The format is the one of `shared/bench/README.md`: one object per line with `name`, `source`,
//! `positions`, `edges`, `robots`, `interest`, `horizon`.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::error::{CoreError, Result};
use super::graph::WaypointGraph;

/// One episode's starting point, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// A name unique within its file.
    name: String,
    /// Where the map came from, free text.
    source: String,
    /// The waypoint graph.
    graph: Arc<WaypointGraph>,
    /// Start waypoint of each robot, distinct.
    robots: Vec<u32>,
    /// Interest waypoints still to visit at t = 0, sorted and distinct. Start waypoints count as visited at
    /// t = 0, so listing one here earns no reward.
    interest: Vec<u32>,
    /// Moves per robot.
    horizon: u32,
}

impl Scenario {
    /// Its name, unique within its file.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Where the map came from, free text.
    pub fn source(&self) -> &str {
        &self.source
    }

    /// The waypoint graph.
    pub fn graph(&self) -> &Arc<WaypointGraph> {
        &self.graph
    }

    /// Start waypoint of each robot, distinct.
    pub fn robots(&self) -> &[u32] {
        &self.robots
    }

    /// Interest waypoints still to visit at t = 0, sorted and distinct.
    pub fn interest(&self) -> &[u32] {
        &self.interest
    }

    /// Moves per robot.
    pub fn horizon(&self) -> u32 {
        self.horizon
    }

    /// Checks robots, interest and horizon against the graph.
    pub fn new(
        name: String,
        source: String,
        graph: Arc<WaypointGraph>,
        robots: Vec<u32>,
        mut interest: Vec<u32>,
        horizon: u32,
    ) -> Result<Self> {
        let n = graph.len();
        if n == 0 {
            return Err(CoreError::invalid("positions", "the graph has no waypoints"));
        }
        if robots.is_empty() {
            return Err(CoreError::invalid("robots", "at least one robot is needed"));
        }
        let mut holder = vec![usize::MAX; n];
        for (i, &w) in robots.iter().enumerate() {
            if w as usize >= n {
                return Err(CoreError::invalid(
                    format!("robots[{i}]"),
                    format!("waypoint {w} does not exist (graph has {n} waypoints)"),
                ));
            }
            if holder[w as usize] != usize::MAX {
                return Err(CoreError::invalid(
                    format!("robots[{i}]"),
                    format!("waypoint {w} already holds robot {}", holder[w as usize]),
                ));
            }
            holder[w as usize] = i;
        }
        for (i, &w) in interest.iter().enumerate() {
            if w as usize >= n {
                return Err(CoreError::invalid(
                    format!("interest[{i}]"),
                    format!("waypoint {w} does not exist (graph has {n} waypoints)"),
                ));
            }
        }
        interest.sort_unstable();
        if let Some(pair) = interest.windows(2).find(|p| p[0] == p[1]) {
            return Err(CoreError::invalid("interest", format!("waypoint {} is listed twice", pair[0])));
        }
        if horizon == 0 {
            return Err(CoreError::invalid("horizon", "must be at least 1 move"));
        }
        Ok(Self { name, source, graph, robots, interest, horizon })
    }

    /// Number of interest waypoints that can still earn reward (interest minus start waypoints).
    pub fn reachable_reward_bound(&self) -> usize {
        self.interest.iter().filter(|w| !self.robots.contains(w)).count()
    }
}

/// The wire form of one scenario line.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ScenarioLine {
    name: String,
    #[serde(default)]
    source: String,
    positions: Vec<[f64; 2]>,
    edges: Vec<[u32; 2]>,
    robots: Vec<u32>,
    interest: Vec<u32>,
    horizon: u32,
}

/// Parses a JSON Lines scenario file; blank lines are skipped. Errors name the file, the line and the field.
pub fn parse_scenarios(text: &str, file: &str) -> Result<Vec<Scenario>> {
    let mut out = Vec::new();
    for (idx, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let line_no = idx + 1;
        let location = format!("line {line_no}");
        let mut de = serde_json::Deserializer::from_str(line);
        let raw: ScenarioLine = serde_path_to_error::deserialize(&mut de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            let where_ =
                if path == "." || path == "?" { location.clone() } else { format!("{location}: {path}") };
            CoreError::format(file, where_, strip_position(&inner.to_string()))
        })?;
        out.push(scenario_from_line(raw).map_err(|e| e.in_file(file, &location))?);
    }
    if out.is_empty() {
        return Err(CoreError::format(file, "line 1", "the file holds no scenario"));
    }
    Ok(out)
}

/// Drops serde_json's "at line 1 column N" (the line is always 1 here; we report the file's line).
fn strip_position(message: &str) -> String {
    match message.rfind(" at line ") {
        Some(i) => message[..i].to_string(),
        None => message.to_string(),
    }
}

fn scenario_from_line(raw: ScenarioLine) -> Result<Scenario> {
    let edges: Vec<(u32, u32)> = raw.edges.iter().map(|e| (e[0], e[1])).collect();
    let graph = WaypointGraph::new(raw.positions, &edges)?;
    Scenario::new(raw.name, raw.source, Arc::new(graph), raw.robots, raw.interest, raw.horizon)
}

/// One scenario as a single JSON line (no trailing newline).
pub fn scenario_to_json_line(scenario: &Scenario) -> String {
    let line = ScenarioLine {
        name: scenario.name.clone(),
        source: scenario.source.clone(),
        positions: scenario.graph.positions().to_vec(),
        edges: scenario.graph.edges().map(|(a, b)| [a, b]).collect(),
        robots: scenario.robots.clone(),
        interest: scenario.interest.clone(),
        horizon: scenario.horizon,
    };
    // Serialising plain numbers and strings cannot fail.
    serde_json::to_string(&line).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    const LINE: &str = r#"{"name":"a","source":"t","positions":[[0,0],[5,0],[10,0]],"edges":[[0,1],[1,2]],"robots":[0],"interest":[2],"horizon":4}"#;

    #[test]
    fn round_trip() {
        let s = parse_scenarios(&format!("{LINE}\n\n{LINE}\n"), "s.jsonl").unwrap();
        assert_eq!(s.len(), 2);
        let again = parse_scenarios(&scenario_to_json_line(&s[0]), "t.jsonl").unwrap();
        assert_eq!(again[0], s[0]);
    }

    fn err(line: &str) -> String {
        parse_scenarios(&format!("{LINE}\n{line}\n"), "s.jsonl").unwrap_err().to_string()
    }

    #[test]
    fn errors_name_file_line_and_field() {
        assert_eq!(err("{"), "s.jsonl: line 2: EOF while parsing an object");
        assert!(err(&LINE.replace("[1,2]]", "[1,7]]")).starts_with("s.jsonl: line 2: edges[1]: waypoint 7"));
        assert!(
            err(&LINE.replace("\"robots\":[0]", "\"robots\":[9]")).starts_with("s.jsonl: line 2: robots[0]")
        );
        assert!(err(&LINE.replace("\"robots\":[0]", "\"robots\":[1,1]")).contains("already holds robot 0"));
        assert!(err(&LINE.replace("\"robots\":[0]", "\"robots\":[]")).contains("robots: at least one"));
        assert!(err(&LINE.replace("[5,0]", "[5,\"x\"]")).starts_with("s.jsonl: line 2: positions[1][1]"));
        assert!(err(&LINE.replace("[5,0]", "[5,1e999]")).starts_with("s.jsonl: line 2: positions[1][1]"));
        assert!(err(&LINE.replace("\"horizon\":4", "\"horizon\":0")).contains("horizon"));
        assert!(err(&LINE.replace(",\"horizon\":4", "")).contains("missing field `horizon`"));
        assert!(err(&LINE.replace("[[0,0],[5,0],[10,0]]", "[]")).contains("edges[0]"));
        assert!(
            err(r#"{"name":"e","positions":[],"edges":[],"robots":[0],"interest":[],"horizon":1}"#)
                .contains("no waypoints")
        );
        assert!(parse_scenarios("\n", "empty.jsonl").unwrap_err().to_string().contains("no scenario"));
    }
}
