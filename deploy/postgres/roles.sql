-- lvmcal PostgreSQL roles (docs/audit.md, issue 13). Run once per database as a superuser,
-- before the first `lvmcal migrate`:
--
--   psql -v ON_ERROR_STOP=1 -v owner_password=... -v app_password=... -d lvmcal \
--        -f deploy/postgres/roles.sql
--
-- docker-compose.yml mounts it into /docker-entrypoint-initdb.d, where the postgres image
-- runs it in POSTGRES_DB as POSTGRES_USER on the first start. Idempotent; running it again
-- after the migrations also (re)grants the application role on the existing tables.
--
--   lvmcal_owner  runs the migrations (the `migrate` service): owns the tables, the trigger
--                 functions and the triggers. Not a superuser: it cannot set
--                 session_replication_role, so the triggers fire for it too (TRUNCATE,
--                 head rewinds and DELETE are refused); only ALTER TABLE ... DISABLE
--                 TRIGGER could switch them off, and what that would let it do is still
--                 detected (keyed chain, checkpoints outside the database).
--   lvmcal_app    what the API and the workers connect as: SELECT, INSERT, UPDATE on the
--                 tables; no UPDATE of audit_events, no INSERT into audit_head; no DELETE,
--                 TRUNCATE or TRIGGER anywhere; owns nothing, so it can neither disable nor
--                 drop a trigger. Its name is LVMCAL_DB_APP_ROLE for `lvmcal migrate`.
--
-- Variables (psql -v): owner, app (role names), owner_password, app_password.

\set ON_ERROR_STOP on
\if :{?owner}
\else
\set owner lvmcal_owner
\endif
\if :{?app}
\else
\set app lvmcal_app
\endif
\if :{?owner_password}
\else
\set owner_password lvmcal_owner
\endif
\if :{?app_password}
\else
\set app_password lvmcal_app
\endif

SELECT current_database() AS dbname,
       NOT EXISTS (SELECT 1 FROM pg_roles WHERE rolname = :'owner') AS create_owner,
       NOT EXISTS (SELECT 1 FROM pg_roles WHERE rolname = :'app') AS create_app \gset

\if :create_owner
CREATE ROLE :"owner" LOGIN PASSWORD :'owner_password';
\endif
\if :create_app
CREATE ROLE :"app" LOGIN PASSWORD :'app_password';
\endif
ALTER ROLE :"owner" NOSUPERUSER NOCREATEDB NOCREATEROLE NOREPLICATION NOBYPASSRLS;
ALTER ROLE :"app" NOSUPERUSER NOCREATEDB NOCREATEROLE NOREPLICATION NOBYPASSRLS;
REVOKE :"owner" FROM :"app";

REVOKE ALL ON DATABASE :"dbname" FROM PUBLIC;
GRANT CONNECT, TEMPORARY ON DATABASE :"dbname" TO :"owner";
GRANT CONNECT ON DATABASE :"dbname" TO :"app";
REVOKE CREATE ON SCHEMA public FROM PUBLIC;
GRANT USAGE, CREATE ON SCHEMA public TO :"owner";
GRANT USAGE ON SCHEMA public TO :"app";

-- tables and sequences the owner creates (every migration): rows readable and writable by
-- the application, never deletable (migration 0008 narrows the audit tables further)
ALTER DEFAULT PRIVILEGES FOR ROLE :"owner" IN SCHEMA public
    GRANT SELECT, INSERT, UPDATE ON TABLES TO :"app";
ALTER DEFAULT PRIVILEGES FOR ROLE :"owner" IN SCHEMA public
    GRANT USAGE, SELECT ON SEQUENCES TO :"app";

-- a database migrated already (the same grants migration 0008 gives)
SELECT to_regclass('public.audit_head') IS NOT NULL AS migrated \gset
\if :migrated
REVOKE ALL ON ALL TABLES IN SCHEMA public FROM :"app";
GRANT SELECT, INSERT, UPDATE ON ALL TABLES IN SCHEMA public TO :"app";
REVOKE UPDATE ON public.audit_events FROM :"app";
REVOKE INSERT ON public.audit_head FROM :"app";
REVOKE INSERT, UPDATE ON public.alembic_version FROM :"app";
GRANT USAGE, SELECT ON ALL SEQUENCES IN SCHEMA public TO :"app";
\endif
