//! A PostgreSQL schema of its own per test, on this machine's server.

/// A schema of its own on this machine's PostgreSQL (`COVPLAN_TEST_POSTGRES` overrides the server),
/// dropped when the guard goes.
pub(crate) struct PgSchema {
    pub(crate) admin: String,
    pub(crate) name: String,
}

impl PgSchema {
    pub(crate) fn new(tag: &str) -> Self {
        let admin = std::env::var("COVPLAN_TEST_POSTGRES")
            .unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/test".into());
        let name = format!("covplan_{tag}_{}", std::process::id());
        let schema = Self { admin, name };
        schema.run(&format!("DROP SCHEMA IF EXISTS {0} CASCADE; CREATE SCHEMA {0}", schema.name));
        schema
    }

    /// The store URL for the service: the schema as the connection's search path.
    pub(crate) fn url(&self) -> String {
        format!("{}?options=-csearch_path%3D{}", self.admin, self.name)
    }

    /// Runs `sql` on a thread of its own (the sync client must not run on the test's runtime).
    pub(crate) fn run(&self, sql: &str) {
        let (admin, sql) = (self.admin.clone(), sql.to_string());
        std::thread::spawn(move || {
            let mut client = postgres::Client::connect(&admin, postgres::NoTls)
                .unwrap_or_else(|e| panic!("PostgreSQL at {admin} (.ci/run starts it): {e}"));
            client.batch_execute(&sql).unwrap();
        })
        .join()
        .unwrap();
    }
}

impl PgSchema {
    /// The first column of `sql`'s rows, as text (tables named with the schema: `{schema}.plan_jobs`).
    pub(crate) fn texts(&self, sql: &str) -> Vec<Option<String>> {
        let (admin, sql) = (self.admin.clone(), sql.replace("{schema}", &self.name));
        std::thread::spawn(move || {
            let mut client = postgres::Client::connect(&admin, postgres::NoTls).unwrap();
            client.query(&sql, &[]).unwrap().iter().map(|r| r.get(0)).collect()
        })
        .join()
        .unwrap()
    }
}

impl Drop for PgSchema {
    fn drop(&mut self) {
        self.run(&format!("DROP SCHEMA IF EXISTS {} CASCADE", self.name));
    }
}
