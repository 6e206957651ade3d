//! `hilt token`: make, list and revoke API tokens directly in the server's database (works
//! while the server runs: SQLite in WAL mode takes both, and so does PostgreSQL).

use clap::{Args, Subcommand};

use crate::store::tokens::{self, Scope, TokenParts};
use crate::store::Db;

#[derive(Args, Debug)]
pub struct TokenArgs {
    #[command(subcommand)]
    pub command: TokenCommand,
    /// The server's database (its data directory, or --database-url).
    #[command(flatten)]
    pub store: crate::config::StoreArgs,
}

#[derive(Subcommand, Debug)]
pub enum TokenCommand {
    /// Make a token and print it (the only time it is shown).
    Create {
        /// read (GET routes, rollouts, evaluations), write (also uploads and jobs) or admin
        /// (also tokens).
        #[arg(long)]
        scope: Scope,
        /// A note to tell tokens apart.
        #[arg(long, default_value = "")]
        name: String,
    },
    /// List tokens (ids and scopes, never secrets).
    List,
    /// Revoke a token by id (the part after `hilt_`).
    Revoke { id: String },
}

pub fn run(args: TokenArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let db = Db::connect(&args.store.location()?, 1).await?;
        match args.command {
            TokenCommand::Create { scope, name } => {
                let (token, id, secret) = tokens::generate();
                tokens::insert(
                    &db.writer,
                    &TokenParts {
                        id: &id,
                        secret: &secret,
                    },
                    scope,
                    &name,
                )
                .await?;
                println!("{token}");
            }
            TokenCommand::List => {
                for t in tokens::list(&db.reader).await? {
                    println!(
                        "{}\t{}\t{}\t{}{}",
                        t.id,
                        t.scope,
                        crate::store::rfc3339(t.created_at),
                        t.name,
                        if t.revoked { "\t(revoked)" } else { "" }
                    );
                }
            }
            TokenCommand::Revoke { id } => {
                anyhow::ensure!(
                    tokens::revoke(&db.writer, &id).await?,
                    "no live token {id:?}"
                );
                println!("revoked {id} (servers stop honouring it within 30 s)");
            }
        }
        db.close().await;
        Ok(())
    })
}
