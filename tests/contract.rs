//! The one wire contract: the OpenAPI document is generated from the proto and the route table, every
//! proto field is in its schema with its type, every RPC has a route, and REST takes the proto3 JSON that
//! `MessageToJson` and grpcurl write.

mod common;

use std::collections::BTreeSet;

use covplan::service::Limits;
use covplan::service::http::{openapi_document, routes};
use covplan::service::messages::pb;
use prost::Message;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet};
use serde_json::{Value, json};

use common::server::{json_snapshot, pb_snapshot, start, sub_map};

fn proto_file() -> FileDescriptorProto {
    let set = FileDescriptorSet::decode(pb::FILE_DESCRIPTOR_SET).unwrap();
    set.file.into_iter().find(|f| f.package() == "covplan.v1").unwrap()
}

/// The JSON types a schema allows (`type` alone or in a list; through `anyOf`/`oneOf` alternatives).
fn types(schema: &Value) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    match &schema["type"] {
        Value::String(t) => {
            out.insert(t.clone());
        }
        Value::Array(ts) => out.extend(ts.iter().filter_map(|t| t.as_str().map(str::to_string))),
        _ => {}
    }
    for key in ["anyOf", "oneOf"] {
        for alt in schema[key].as_array().into_iter().flatten() {
            out.extend(types(alt));
        }
    }
    out
}

fn refs(schema: &Value) -> Vec<String> {
    let mut out: Vec<String> = schema["$ref"].as_str().map(str::to_string).into_iter().collect();
    for key in ["anyOf", "oneOf"] {
        for alt in schema[key].as_array().into_iter().flatten() {
            out.extend(refs(alt));
        }
    }
    out
}

/// Checks one field's value schema against the proto3 JSON mapping, written out here independently of
/// the generator.
fn check_value(
    file: &FileDescriptorProto,
    msg: &DescriptorProto,
    field: &FieldDescriptorProto,
    schema: &Value,
) {
    let at = format!("{}.{}", msg.name(), field.name());
    let t = types(schema);
    let has = |name: &str| t.contains(name);
    match field.r#type() {
        Type::Double | Type::Float => assert!(has("number") && has("string"), "{at}: {schema}"),
        Type::Uint64 | Type::Uint32 | Type::Int64 | Type::Int32 | Type::Fixed64 | Type::Fixed32 => {
            assert!(
                has("integer") && has("string"),
                "{at}: integers are numbers or decimal strings: {schema}"
            )
        }
        Type::Bool => assert!(has("boolean"), "{at}: {schema}"),
        Type::String => assert!(has("string"), "{at}: {schema}"),
        Type::Enum => {
            let name = field.type_name().rsplit('.').next().unwrap();
            let e = file.enum_type.iter().find(|e| e.name() == name).unwrap();
            let names: Vec<Value> = e.value.iter().map(|v| json!(v.name())).collect();
            let alts =
                schema["oneOf"].as_array().unwrap_or_else(|| panic!("{at}: enum without oneOf: {schema}"));
            assert!(
                alts.iter().any(|a| a["enum"].as_array() == Some(&names)),
                "{at}: the enum's names {names:?} are not in {schema}"
            );
        }
        Type::Message => {
            let name = field.type_name().rsplit('.').next().unwrap();
            assert!(
                refs(schema).contains(&format!("#/components/schemas/{name}")),
                "{at}: no reference to {name}: {schema}"
            );
        }
        other => panic!("{at}: the proto uses {other:?}, which this test does not know"),
    }
}

#[test]
fn every_proto_field_is_in_the_openapi_schema_with_its_type() {
    let file = proto_file();
    let doc = openapi_document().unwrap();
    let schemas = &doc["components"]["schemas"];
    assert!(file.message_type.len() >= 20, "{}", file.message_type.len());
    for msg in &file.message_type {
        let schema = &schemas[msg.name()];
        assert_eq!(schema["type"], "object", "{} has no object schema", msg.name());
        let properties = schema["properties"].as_object().unwrap();
        let fields: BTreeSet<&str> = msg.field.iter().map(|f| f.json_name()).collect();
        let documented: BTreeSet<&str> = properties.keys().map(String::as_str).collect();
        assert_eq!(
            documented,
            fields,
            "{}: the schema's properties are not the message's fields",
            msg.name()
        );
        for field in &msg.field {
            let property = &properties[field.json_name()];
            if field.label() == Label::Repeated {
                assert_eq!(types(property), BTreeSet::from(["array".to_string()]), "{}", field.name());
                check_value(&file, msg, field, &property["items"]);
            } else {
                check_value(&file, msg, field, property);
                // proto3 JSON reads `null` as absent for messages and `optional` fields only.
                let nullable = field.r#type() == Type::Message || field.proto3_optional();
                assert_eq!(types(property).contains("null"), nullable, "{}.{}", msg.name(), field.name());
            }
        }
    }
}

#[test]
fn every_rpc_has_a_route_and_the_document_lists_exactly_the_routes() {
    let file = proto_file();
    let table = routes();
    let rpcs: Vec<&str> = file.service.iter().flat_map(|s| &s.method).map(|m| m.name()).collect();
    assert!(rpcs.len() >= 12, "{rpcs:?}");
    for rpc in &rpcs {
        assert!(table.iter().any(|r| r.rpc == Some(*rpc)), "RPC {rpc} has no REST route");
    }
    for route in &table {
        if let Some(rpc) = route.rpc {
            assert!(rpcs.contains(&rpc), "route {} mirrors {rpc}, which the proto lacks", route.path);
        }
    }
    let doc = openapi_document().unwrap();
    let mut documented = BTreeSet::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for method in item.as_object().unwrap().keys() {
            documented.insert((method.to_uppercase(), path.clone()));
        }
    }
    let routed: BTreeSet<(String, String)> =
        table.iter().map(|r| (r.verb.name().to_string(), r.path.to_string())).collect();
    assert_eq!(documented, routed);
    // A streaming RPC is documented as Server-Sent Events, a unary one with its response message.
    for route in table.iter().filter(|r| r.rpc.is_some()) {
        let op = &doc["paths"][route.path][route.verb.name().to_lowercase()];
        let content = op["responses"]["200"]["content"].as_object().unwrap();
        let method = file.service[0].method.iter().find(|m| Some(m.name()) == route.rpc).unwrap();
        let media = if method.server_streaming() { "text/event-stream" } else { "application/json" };
        assert!(content.contains_key(media), "{}: {content:?}", route.path);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rest_takes_message_to_json_bodies_on_every_route() {
    let server = start(Limits::default()).await;
    let base = format!("http://{}", server.addr);
    let http = reqwest::Client::new();
    // What `json_format.MessageToJson` writes: lowerCamelCase names, 64-bit integers as strings,
    // enums by name, default values left out (no `interest: false`, no zero coordinates).
    let snap = pb_snapshot(&sub_map(0));
    let snapshot = json!({
        "waypoints": snap.waypoints.iter().map(|w| {
            let mut o = json!({});
            if w.id != 0 { o["id"] = json!(w.id.to_string()); }
            if w.x != 0.0 { o["x"] = json!(w.x); }
            if w.y != 0.0 { o["y"] = json!(w.y); }
            if w.interest { o["interest"] = json!(true); }
            o
        }).collect::<Vec<_>>(),
        "edges": snap.edges.iter().map(|e| {
            let mut o = json!({});
            if e.a != 0 { o["a"] = json!(e.a.to_string()); }
            if e.b != 0 { o["b"] = json!(e.b.to_string()); }
            o
        }).collect::<Vec<_>>(),
        "robots": snap.robots.iter().map(|r| {
            let mut o = json!({});
            if r.id != 0 { o["id"] = json!(r.id.to_string()); }
            if r.waypoint != 0 { o["waypoint"] = json!(r.waypoint.to_string()); }
            o
        }).collect::<Vec<_>>(),
    });
    let post = |path: &str, body: Value| {
        http.post(format!("{base}{path}")).header("content-type", "application/json").json(&body).send()
    };
    let ok = |r: reqwest::Response| async move {
        let status = r.status();
        let body: Value = r.json().await.unwrap();
        assert_eq!(status, 200, "{body}");
        body
    };

    let mission = ok(post(
        "/v1/missions",
        json!({ "id": "mtj", "snapshot": snapshot, "task": "TASK_COVERAGE", "controller": "CONTROLLER_GNN" }),
    )
    .await
    .unwrap())
    .await;
    assert_eq!(mission["task"], "TASK_COVERAGE");
    assert_eq!(mission["state"]["missionId"], "mtj");
    assert_eq!(mission["state"]["status"], "MISSION_STATUS_ACTIVE");

    let actions =
        ok(post("/v1/next-actions", json!({ "snapshot": snapshot, "missionId": "mtj" })).await.unwrap())
            .await;
    let first = &actions["actions"][0];
    assert_eq!(first["robot"], snap.robots[0].id.to_string(), "uint64 answers are strings: {first}");
    assert!(first["nextWaypoint"].is_string() && first["heldBack"].is_boolean(), "{first}");
    assert_eq!(actions["model"], "coverage-nl24-v6");

    let plan = ok(post(
        "/v1/plans",
        json!({ "snapshot": snapshot, "horizon": 10, "timeLimitMs": 500, "seed": "7" }),
    )
    .await
    .unwrap())
    .await;
    assert_eq!(plan["walks"].as_array().unwrap().len(), snap.robots.len());
    assert!(plan["status"].as_str().unwrap().starts_with("PLAN_STATUS_"), "{plan}");
    assert!(plan["upperBound"].as_u64().unwrap() >= plan["covered"].as_u64().unwrap());

    let job = ok(post(
        "/v1/plan-jobs",
        json!({ "snapshot": snapshot, "horizon": 10, "timeLimitMs": 200, "maxIterations": "50" }),
    )
    .await
    .unwrap())
    .await;
    assert_eq!(job["status"], "JOB_STATUS_QUEUED");
    let id = job["id"].as_str().unwrap();
    let fetched = ok(http.get(format!("{base}/v1/plan-jobs/{id}")).send().await.unwrap()).await;
    assert_eq!(fetched["id"], id);

    let page = ok(http.get(format!("{base}/v1/missions?pageSize=1")).send().await.unwrap()).await;
    assert_eq!(page["missions"][0]["id"], "mtj");
    let models = ok(http.get(format!("{base}/v1/models")).send().await.unwrap()).await;
    assert!(models["models"].as_array().unwrap().iter().any(|m| m["isDefault"] == true));
    assert!(models["models"][0]["architecture"].as_str().unwrap().starts_with("ARCHITECTURE_"));

    // The proto field names and plain numbers are read too, as proto3 JSON parsers must.
    let plain = json!({ "snapshot": json_snapshot(&snap), "mission_id": "mtj" });
    ok(post("/v1/next-actions", plain).await.unwrap()).await;
    // An enum by number, as proto3 JSON allows.
    let by_number = json!({ "snapshot": snapshot, "task": 2, "controller": 2 });
    let m2 = ok(post("/v1/missions", by_number).await.unwrap()).await;
    assert_eq!(m2["task"], "TASK_EXPLORATION");
    assert_eq!(m2["controller"], "CONTROLLER_GREEDY");
}
