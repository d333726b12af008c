//! The REST API's OpenAPI document, generated: the routes come from the one route table (`http::routes`),
//! each RPC route's schemas, descriptions and parameters from the proto's descriptor set, in the proto3
//! JSON mapping the REST bodies use. Nothing here is written by hand but the non-RPC routes' few lines.

use prost::Message;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet};
use serde_json::{Map, Value, json};

/// The package whose messages are the REST bodies.
const PACKAGE: &str = "covplan.v1";

/// An HTTP method of a route.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verb {
    /// GET.
    Get,
    /// POST, with a JSON body.
    Post,
    /// DELETE.
    Delete,
}

impl Verb {
    /// The method's name, upper case.
    pub fn name(self) -> &'static str {
        match self {
            Self::Get => "GET",
            Self::Post => "POST",
            Self::Delete => "DELETE",
        }
    }
}

/// What a route answers with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Answer {
    /// The RPC's response message, as JSON.
    Message,
    /// Server-Sent Events of this name, each carrying one response message.
    Events(&'static str),
    /// A small JSON object outside the proto (health probes), described by these lines.
    Probe(&'static str),
    /// Text of this media type (metrics, this document).
    Text(&'static str),
}

/// One REST route: the router and the OpenAPI document are both built from a table of these.
#[derive(Debug, Clone, Copy)]
pub struct Route<H> {
    /// Its method.
    pub verb: Verb,
    /// Its path, with `{id}` for the one path parameter routes have.
    pub path: &'static str,
    /// The `covplan.v1.Planner` RPC it mirrors, if any.
    pub rpc: Option<&'static str>,
    /// What it answers with.
    pub answer: Answer,
    /// One line for routes that mirror no RPC (an RPC's description is its proto comment).
    pub summary: &'static str,
    /// It honours `X-Timeout-Ms`.
    pub timeout: bool,
    /// Its handler (the router's; the document ignores it).
    pub handler: H,
}

/// The proto's descriptors, decoded.
#[derive(Debug)]
pub struct Descriptors {
    file: FileDescriptorProto,
}

impl Descriptors {
    /// Decodes the encoded file descriptor set and picks the service's file.
    pub fn decode(encoded: &[u8]) -> Result<Self, String> {
        let set = FileDescriptorSet::decode(encoded).map_err(|e| format!("descriptor set: {e}"))?;
        let file = set
            .file
            .into_iter()
            .find(|f| f.package() == PACKAGE)
            .ok_or_else(|| format!("descriptor set: no file of package {PACKAGE}"))?;
        Ok(Self { file })
    }

    /// The message named `name` (without the package).
    pub fn message(&self, name: &str) -> Option<&DescriptorProto> {
        self.file.message_type.iter().find(|m| m.name() == name)
    }

    /// Every message of the package.
    pub fn messages(&self) -> &[DescriptorProto] {
        &self.file.message_type
    }

    /// `(input, output, server streaming)` message names of the RPC `name`.
    pub fn rpc(&self, name: &str) -> Option<(&str, &str, bool)> {
        self.file
            .service
            .iter()
            .flat_map(|s| &s.method)
            .find(|m| m.name() == name)
            .map(|m| (short(m.input_type()), short(m.output_type()), m.server_streaming()))
    }

    /// Every RPC name of the service.
    pub fn rpcs(&self) -> Vec<&str> {
        self.file.service.iter().flat_map(|s| &s.method).map(|m| m.name()).collect()
    }

    /// The leading comment at the descriptor `path` (see `SourceCodeInfo`), trimmed to one paragraph.
    fn comment(&self, path: &[i32]) -> Option<String> {
        let info = self.file.source_code_info.as_ref()?;
        let text = info.location.iter().find(|l| l.path == path)?.leading_comments();
        let text = text.split_whitespace().collect::<Vec<_>>().join(" ");
        (!text.is_empty()).then_some(text)
    }

    fn message_comment(&self, index: usize) -> Option<String> {
        self.comment(&[4, index as i32])
    }

    fn field_comment(&self, message: usize, field: usize) -> Option<String> {
        self.comment(&[4, message as i32, 2, field as i32])
    }

    fn rpc_comment(&self, name: &str) -> Option<String> {
        let index = self.file.service.first()?.method.iter().position(|m| m.name() == name)?;
        self.comment(&[6, 0, 2, index as i32])
    }

    fn enum_values(&self, name: &str) -> Option<(Vec<&str>, Vec<i32>)> {
        let e = self.file.enum_type.iter().find(|e| e.name() == name)?;
        Some((e.value.iter().map(|v| v.name()).collect(), e.value.iter().map(|v| v.number()).collect()))
    }
}

/// `.covplan.v1.Snapshot` -> `Snapshot`.
fn short(type_name: &str) -> &str {
    type_name.rsplit('.').next().unwrap_or(type_name)
}

/// A number as proto3 JSON parsers read it (here: `str::parse` of a float), for the string form.
const FLOAT_PATTERN: &str =
    r"^[+-]?(([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?|[iI][nN][fF]([iI][nN][iI][tT][yY])?|[nN][aA][nN])$";

/// The JSON Schema of one field's value (one element of a repeated field), as the REST bodies read and
/// write it: 64- and 32-bit integers as numbers or decimal strings, floats also as numeric strings or
/// `NaN`/`Infinity`, enums by name or number, messages by reference.
pub fn value_schema(d: &Descriptors, field: &FieldDescriptorProto) -> Value {
    let integer = |max: u64| json!({ "type": ["integer", "string"], "minimum": 0, "maximum": max, "pattern": r"^\+?[0-9]+$" });
    match field.r#type() {
        Type::Double | Type::Float => json!({ "type": ["number", "string"], "pattern": FLOAT_PATTERN }),
        Type::Uint64 | Type::Fixed64 => integer(u64::MAX),
        Type::Uint32 | Type::Fixed32 => integer(u64::from(u32::MAX)),
        Type::Bool => json!({ "type": "boolean" }),
        Type::String => json!({ "type": "string" }),
        Type::Enum => {
            let name = short(field.type_name());
            let (names, numbers) = d.enum_values(name).unwrap_or_default();
            json!({ "oneOf": [
                { "type": "string", "enum": names },
                { "type": "integer", "enum": numbers },
            ] })
        }
        Type::Message => json!({ "$ref": format!("#/components/schemas/{}", short(field.type_name())) }),
        // The proto uses none of the others; a field of such a type is documented as any value, and
        // the schema test fails on it.
        _ => json!({}),
    }
}

/// The JSON Schema of a field: a list for repeated ones; `null` is allowed where proto3 JSON parsers
/// read it as absent (message and `optional` fields).
pub fn field_schema(d: &Descriptors, field: &FieldDescriptorProto) -> Value {
    let value = value_schema(d, field);
    if field.label() == Label::Repeated {
        return json!({ "type": "array", "items": value });
    }
    let nullable = field.r#type() == Type::Message || field.proto3_optional();
    if !nullable {
        return value;
    }
    match value {
        Value::Object(mut o) if o.contains_key("type") => {
            let mut types = match o.remove("type") {
                Some(Value::Array(t)) => t,
                Some(t) => vec![t],
                None => Vec::new(),
            };
            types.push(json!("null"));
            o.insert("type".into(), Value::Array(types));
            Value::Object(o)
        }
        other => json!({ "anyOf": [other, { "type": "null" }] }),
    }
}

fn message_schema(d: &Descriptors, index: usize, message: &DescriptorProto) -> Value {
    let mut properties = Map::new();
    for (i, field) in message.field.iter().enumerate() {
        let mut schema = field_schema(d, field);
        if let (Some(text), Value::Object(o)) = (d.field_comment(index, i), &mut schema) {
            o.insert("description".into(), json!(text));
        }
        properties.insert(field.json_name().to_string(), schema);
    }
    let mut schema = json!({
        "type": "object",
        // Unknown fields are refused, so a misspelt name is an error, not silently ignored.
        "additionalProperties": false,
        "properties": properties,
    });
    if let Some(text) = d.message_comment(index) {
        schema["description"] = json!(text);
    }
    schema
}

fn error_schema() -> Value {
    json!({
        "type": "object",
        "additionalProperties": false,
        "properties": { "error": {
            "type": "object",
            "additionalProperties": false,
            "properties": {
                "code": { "type": "string", "description": "The gRPC status code name, e.g. INVALID_ARGUMENT." },
                "field": { "type": ["string", "null"], "description": "The field at fault, for INVALID_ARGUMENT." },
                "message": { "type": "string" },
            },
        } },
    })
}

fn error_response(description: &str) -> Value {
    json!({
        "description": description,
        "content": { "application/json": { "schema": { "$ref": "#/components/schemas/Error" } } },
    })
}

/// The error statuses every API route may answer with.
fn error_responses(route_has_body: bool, creates: bool) -> Map<String, Value> {
    let mut r = Map::new();
    r.insert("400".into(), error_response("Invalid argument; the error names the field."));
    r.insert("401".into(), error_response("A bearer token is required or wrong (with --auth-token-file)."));
    r.insert("404".into(), error_response("No such job, mission or model."));
    r.insert("405".into(), error_response("The route exists, but not with this method (see `Allow`)."));
    if creates {
        r.insert("409".into(), error_response("A mission with this id exists already."));
    }
    if route_has_body {
        r.insert("413".into(), error_response("The body is over max_request_bytes."));
        r.insert("415".into(), error_response("The body is not declared as JSON (content-type)."));
    }
    let mut busy = error_response(
        "A budget is spent for now (worker slots, stored jobs, plan or mission memory); retry after `Retry-After` seconds.",
    );
    busy["headers"] = json!({ "Retry-After": { "schema": { "type": "integer" } } });
    r.insert("429".into(), busy);
    r.insert("503".into(), error_response("The server is shutting down, or a dependency is unavailable."));
    r.insert("504".into(), error_response("The request's deadline (X-Timeout-Ms) passed."));
    r
}

fn events_response(event: &str, message: &str) -> Value {
    json!({
        "description": format!("Server-Sent Events named `{event}`, each event's data one JSON {message}; an `error` event (the error body) ends a stream early."),
        "content": { "text/event-stream": { "schema": { "type": "string" } } },
    })
}

fn operation<H>(d: &Descriptors, route: &Route<H>) -> Result<Value, String> {
    let mut op = Map::new();
    let mut parameters = Vec::new();
    let mut responses = Map::new();
    if route.timeout {
        parameters.push(json!({
            "name": "X-Timeout-Ms", "in": "header", "required": false,
            "description": "Deadline of the request in milliseconds (default: the server's request timeout).",
            "schema": { "type": "integer", "minimum": 100, "maximum": 3_600_000 },
        }));
    }
    match route.rpc {
        Some(rpc) => {
            let (input, output, _) =
                d.rpc(rpc).ok_or_else(|| format!("route {}: no RPC {rpc}", route.path))?;
            op.insert("operationId".into(), json!(rpc));
            let summary = d.rpc_comment(rpc).unwrap_or_else(|| rpc.to_string());
            op.insert("summary".into(), json!(format!("{rpc}: {summary}")));
            let message = d.message(input).ok_or_else(|| format!("RPC {rpc}: no message {input}"))?;
            if route.verb == Verb::Post {
                op.insert(
                    "requestBody".into(),
                    json!({ "required": true, "content": { "application/json": {
                        "schema": { "$ref": format!("#/components/schemas/{input}") } } } }),
                );
            } else {
                // Without a body the request message's fields are the path parameter and the query.
                for field in &message.field {
                    let placeholder = format!("{{{}}}", field.name());
                    let (place, name) = if route.path.contains(&placeholder) {
                        ("path", field.name())
                    } else {
                        ("query", field.json_name())
                    };
                    let mut schema = value_schema(d, field);
                    if place == "query" && field.r#type() == Type::Uint32 {
                        // A query parameter is text already: a number, written in decimal.
                        schema = json!({ "type": "integer", "minimum": 0, "maximum": u32::MAX });
                    }
                    parameters.push(json!({
                        "name": name, "in": place, "required": place == "path", "schema": schema,
                    }));
                }
            }
            let ok = match route.answer {
                Answer::Events(event) => events_response(event, output),
                _ => json!({ "description": "OK", "content": { "application/json": {
                    "schema": { "$ref": format!("#/components/schemas/{output}") } } } }),
            };
            responses.insert("200".into(), ok);
            responses.extend(error_responses(route.verb == Verb::Post, rpc == "CreateMission"));
        }
        None => {
            op.insert("operationId".into(), json!(operation_id(route.path)));
            op.insert("summary".into(), json!(route.summary));
            let ok = match route.answer {
                Answer::Probe(schema) => {
                    let schema: Value =
                        serde_json::from_str(schema).map_err(|e| format!("route {}: {e}", route.path))?;
                    json!({ "description": "OK", "content": { "application/json": { "schema": schema } } })
                }
                Answer::Text(media) => {
                    json!({ "description": "OK", "content": { media: { "schema": { "type": "string" } } } })
                }
                _ => return Err(format!("route {}: mirrors no RPC but answers with a message", route.path)),
            };
            responses.insert("200".into(), ok);
            if route.path == "/readyz" {
                responses.insert(
                    "503".into(),
                    json!({ "description": "Not ready: shutting down, or the state store is unreachable." }),
                );
            }
            // Health probes and the document are open; metrics follow the token like the API.
            op.insert("security".into(), json!([{}]));
        }
    }
    if !parameters.is_empty() {
        op.insert("parameters".into(), Value::Array(parameters));
    }
    op.insert("responses".into(), Value::Object(responses));
    Ok(Value::Object(op))
}

/// `/openapi.json` -> `OpenapiJson`.
fn operation_id(path: &str) -> String {
    path.split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(|w| w[..1].to_ascii_uppercase() + &w[1..])
        .collect()
}

/// The OpenAPI 3.1 document of `routes`, with a schema for every message of the proto.
pub fn document<H>(d: &Descriptors, routes: &[Route<H>]) -> Result<Value, String> {
    let mut paths = Map::new();
    for route in routes {
        let item = paths.entry(route.path.to_string()).or_insert_with(|| json!({}));
        item[route.verb.name().to_ascii_lowercase()] = operation(d, route)?;
    }
    let mut schemas = Map::new();
    for (i, m) in d.messages().iter().enumerate() {
        schemas.insert(m.name().to_string(), message_schema(d, i, m));
    }
    schemas.insert("Error".into(), error_schema());
    Ok(json!({
        "openapi": "3.1.0",
        "info": {
            "title": "covplan planning service",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "The REST mirror of the gRPC service covplan.v1.Planner \
                (proto/covplan/v1/planner.proto), generated from its descriptors: bodies are the proto \
                messages in the proto3 JSON mapping (lowerCamelCase names, the proto names accepted too; \
                64-bit integers as strings; enums by name). Send `Authorization: Bearer <token>` when the \
                server runs with --auth-token-file (health probes are exempt).",
        },
        "servers": [{ "url": "http://127.0.0.1:8080" }],
        "security": [{ "bearer": [] }, {}],
        "paths": paths,
        "components": {
            "schemas": schemas,
            "securitySchemes": { "bearer": { "type": "http", "scheme": "bearer" } },
        },
    }))
}
